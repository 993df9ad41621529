# A latent code of one depth frame, written by dce.
# mean and log_variance have the latent dimension; model_id names the weights that made them.
Header header
string model_id
float32[] mean
float32[] log_variance
================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
