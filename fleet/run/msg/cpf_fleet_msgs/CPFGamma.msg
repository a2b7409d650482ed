# cpf-fleet: the virtual target and the cooperation of one vehicle at one outer-loop step
# (one trace.csv row, docs/outputs.md). gamma-units are the path's own parameter (rad on a
# circle). NaN: not available for this vehicle's controller or set-up (an empty trace cell).
std_msgs/Header header     # stamp: the step's t after the export's epoch; frame_id empty
string vehicle_id          # the vehicle's id in the scenario
float64 gamma              # gamma_i, path parameter of the virtual target [gamma-units]
float64 gamma_dot          # gamma_i rate = u_ref(gamma_i) + u_c (+ v_gamma for lmpc-vt) [gamma-units/s]
float64 u_c                # cooperative correction speed u~_c^i, held until the next step [gamma-units/s]
float64 v_gamma            # virtual-target speed correction of lmpc-vt [gamma-units/s]; NaN for flc
float64 gamma_offset       # formation offset s_i(gamma_i) [gamma-units]; NaN without cooperation
float64 xi                 # xi^_i = (gamma_i - s_i) - mean_j (gamma^_j - s_j) [gamma-units]; NaN without cooperation
bool broadcast             # the vehicle broadcast its information pack (t_k, gamma_i, u~_c^i) at this step
string[] neighbour_ids     # the neighbours j this vehicle estimates, in scenario order
float64[] gamma_hat        # gamma^_j(t) (5.8) per neighbour_ids [gamma-units]; NaN before j's first packet
float64[] info_age_s       # t - t_k of the information behind gamma^_j [s]; NaN as gamma_hat
