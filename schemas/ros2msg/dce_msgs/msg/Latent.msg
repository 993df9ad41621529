# A latent code of one depth frame, written by dce.
# mean and log_variance have the latent dimension; model_id names the weights that made them.
std_msgs/Header header
string model_id
float32[] mean
float32[] log_variance
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
