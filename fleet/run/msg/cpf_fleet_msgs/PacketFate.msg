# cpf-fleet: what became of one acoustic packet for one receiver (one events.csv row,
# docs/outputs.md "events.csv").
std_msgs/Header header                  # stamp: t_sent, when the packet entered the sender's modem; frame_id empty
string kind                             # gamma (a consensus packet) or trajectory (a predicted plan, [collision])
string src                              # sender id
string dst                              # receiver id
uint32 seq                              # the sender's sequence number
string fate                             # delivered, lost, collision, half_duplex, out_of_range, outage, too_large, in_flight
bool delivered                          # fate == delivered
builtin_interfaces/Time delivered_stamp # t_delivered; zero unless delivered
float64 delay_s                         # t_delivered - t_sent [s]; NaN unless delivered
string detail                           # free text per fate (SNR of a link-budget loss, path length, ...)
