# Detail of the ATI force/torque sensor stream, one message per wrench sample
# (published beside /ati/wrench, same header stamp).
#
# header.stamp: wall-clock time of arrival (the CLOCK_MONOTONIC arrival stamp mapped
#   through the session's wall offset; equal to the MCAP log_time).
# header.frame_id: the sensor frame, as on /ati/wrench.
std_msgs/Header header

# RDT sequence number of the datagram (per RDT stream, counts from 1); 0 for transports
# without one (CAN, serial).
uint32 rdt_sequence
# Internal sample counter of the sensor since power-up (RDT ft_sequence); 0 if unknown.
uint32 ft_sequence
# The sensor's 32-bit status word, unchanged (0 means healthy on Net F/T).
uint32 status

# Cumulative counters since the driver started (never reset during a session):
# samples missing according to the sequence numbers,
uint64 lost
# samples received more than once,
uint64 duplicated
# and samples that arrived after a later one.
uint64 out_of_order
