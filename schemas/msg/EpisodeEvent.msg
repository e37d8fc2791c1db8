# Something the operator (or a pedal, or a script) did to the current episode.
#
# header.stamp: wall-clock time of the event (CLOCK_MONOTONIC stamp mapped through the
#   session's wall offset; equal to the MCAP log_time). header.frame_id is empty.
std_msgs/Header header

# Episode number within the session, from 0.
uint32 episode

# One of: start, stop, discard, success, failure.
string event
