# CRTK operating state of one dVRK arm, as its operating_state topic reported it.
#
# header.stamp: wall-clock time of arrival (CLOCK_MONOTONIC stamp mapped through the
#   session's wall offset; equal to the MCAP log_time). header.frame_id is empty.
std_msgs/Header header

# dVRK arm name: PSM1 or PSM2.
string arm
# CRTK state: DISABLED, ENABLED, PAUSED or FAULT; UNKNOWN when the streamer sent a state
# the driver does not know.
string operating_state
# True once the arm has been homed.
bool is_homed
# True while the arm executes a trajectory (move_jp) or another long command.
bool is_busy
