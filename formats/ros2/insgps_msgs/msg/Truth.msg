# insgps truth: one message per truth epoch of a log written by `insgps generate` (lossless: every
# number is the float64 of the in-memory log). Navigation frame NED, body frame FRD.
std_msgs/Header header
float64 latitude
float64 longitude
float64 altitude
float64[3] velocity_ned
float64[4] orientation
float64[3] bias_accel
float64[3] bias_gyro
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
