# A command sent to one dVRK arm by daq, on behalf of a policy runner or a script.
#
# header.stamp: wall-clock time the producer created the command (its CLOCK_MONOTONIC
#   stamp mapped through the session's wall offset; equal to the MCAP log_time).
#   header.frame_id is empty.
std_msgs/Header header

# dVRK arm name: PSM1 or PSM2.
string arm
# servo_jp (direct joint setpoint), move_jp (trajectory to the goal) or hold (stop where
# you are).
string command

# The producer's command counter; a gap means commands were dropped before daq.
uint64 seq
# Goal joint positions: the 6 arm joints (rad, except outer_insertion in m) then the jaw
# (rad). Empty for hold.
float64[] position
# Inference time of the policy step that produced this command, in nanoseconds; 0 when
# the command did not come from a policy.
uint64 inference_ns
# Control ticks whose deadline the runner missed since its previous command.
uint32 deadline_misses
