# foxglove_msgs/msg/LocationFix
# A navigation satellite fix for any Global Navigation Satellite System

# Timestamp of the message
builtin_interfaces/Time timestamp

# Frame for the sensor. Latitude and longitude readings are at the origin of the frame.
string frame_id

# Latitude in degrees
float64 latitude

# Longitude in degrees
float64 longitude

# Altitude in meters
float64 altitude

# Position covariance (m^2) defined relative to a tangential plane through the reported position. The components are East, North, and Up (ENU), in row-major order.
float64[9] position_covariance

uint8 UNKNOWN=0
uint8 APPROXIMATED=1
uint8 DIAGONAL_KNOWN=2
uint8 KNOWN=3

# If `position_covariance` is available, `position_covariance_type` must be set to indicate the type of covariance.
uint8 position_covariance_type

# Compass heading in radians, measured clockwise from true north
float64 heading

# Heading variance in rad^2
float64 heading_variance

# Scalar speed in m/s
float64 speed

# Direction of travel for the reported speed, in radians clockwise from true north
float64 course

# Color used to visualize the location
foxglove_msgs/Color color

# Additional user-provided metadata associated with the location fix. Keys must be unique.
foxglove_msgs/KeyValuePair[] metadata
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: foxglove_msgs/Color
float64 r
float64 g
float64 b
float64 a
================================================================================
MSG: foxglove_msgs/KeyValuePair
string key
string value
