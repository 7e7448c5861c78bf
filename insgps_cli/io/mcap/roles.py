"""Schema names the reader knows and the role (imu, gps, vel, mag, truth) each plays."""

from __future__ import annotations


S_IMU = "sensor_msgs/msg/Imu"
S_FIX = "sensor_msgs/msg/NavSatFix"
S_TWC = "geometry_msgs/msg/TwistWithCovarianceStamped"
S_TW = "geometry_msgs/msg/TwistStamped"
S_MAG = "sensor_msgs/msg/MagneticField"
S_ODOM = "nav_msgs/msg/Odometry"
S_LOCFIX = "foxglove.LocationFix"
S_LOCFIX_ROS = "foxglove_msgs/msg/LocationFix"   # the same in ROS 2 (CDR), as foxglove_msgs defines it
S_TRUTH = "insgps.Truth"                  # our JSON truth (logs written before 2026-12)
S_TRUTH_CDR = "insgps_msgs/msg/Truth"     # our CDR truth

ROLES = ("imu", "gps", "vel", "mag", "truth", "odom")
ROLE_OF = {S_IMU: "imu", S_FIX: "gps", S_LOCFIX: "gps", S_LOCFIX_ROS: "gps", S_TWC: "vel", S_TW: "vel", S_MAG: "mag",
           S_ODOM: "truth", S_TRUTH: "truth", S_TRUTH_CDR: "truth"}
ROLE_NAME = {"imu": "IMU", "gps": "GPS fix", "vel": "GPS velocity", "mag": "magnetometer", "truth": "truth",
             "odom": "odometer"}
#: schemas an odometer topic may have (the twist in the body frame: linear.x = forward speed, x
#: forward in FLU and FRD alike); a channel plays "odom" only when --odom-topic names it or its
#: channel metadata says role = odometer (our writer), since these schemas also carry GNSS velocity
#: (TwistStamped) and reference trajectories (Odometry)
ODOM_SCHEMAS = (S_TW, S_TWC, S_ODOM)
ROLE_FLAG = {r: f"--{r}-topic" for r in ROLES}
CDR_SCHEMAS = (S_IMU, S_FIX, S_LOCFIX_ROS, S_TWC, S_TW, S_MAG, S_ODOM, S_TRUTH_CDR)
JSON_SCHEMAS = (S_LOCFIX, S_TRUTH)
