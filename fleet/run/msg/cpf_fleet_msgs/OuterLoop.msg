# cpf-fleet: the outer loop's Lyapunov quantities and solver outcome at one outer-loop step
# (one trace.csv row, docs/outputs.md). NaN: not available (an empty trace cell); -1 for a
# code or count that does not apply (flc has no solver).
std_msgs/Header header     # stamp: the step's t after the export's epoch; frame_id empty
string vehicle_id          # the vehicle's id in the scenario
bool lost                  # the vehicle is lost: the world holds its plant at zero thrust (only the truth is known)
float64 position_error_m   # |p - p_ref(gamma)|, true position against the reference point [m]
float64 cross_track_m      # distance from the true position to the path curve [m]
float64 clearance_m        # distance to the nearest obstacle boundary, negative inside [m]; NaN without obstacles
float64 lyapunov_m2        # V = 1/2 |e - delta|^2 at the estimate [m^2]
float64 vdot_m2ps          # dV/dt of the applied command [m^2/s]
float64 vdot_bound_m2ps    # the bound the outer loop enforced [m^2/s]
float64 vdot_ref_m2ps      # the FLC bound -eps' K tanh(eps) (4.21) [m^2/s]
bool saturated             # the unsaturated reference law lies outside the input set U
float64 u_bar_mps          # unsaturated reference law, surge [m/s]
float64 r_bar_radps        # unsaturated reference law, yaw rate [rad/s]
float64 slack_m2ps         # slack of the contractive constraint [m^2/s]; NaN for flc
int8 solver_status         # docs/outputs.md "Solver status codes" (0 success); -1 for flc
int32 iterations           # NLP iterations; -1 for flc
bool fallback              # the saturated FLC law was applied instead of the OCP solution
