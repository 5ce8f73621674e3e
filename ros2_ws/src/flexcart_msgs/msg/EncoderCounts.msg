# Raw quadrature encoder counts of every cart, as the Q4 counters count them.
# Index 0 is the active (motor-driven) cart; the last index is the controlled passive cart.
# Position in metres = counts * encoder_resolution (2.275e-5 m/count on the rig).
std_msgs/Header header
# Plant sample index: 0 for the initial state, +1 per plant step. Lockstep uses it as the
# handshake (the controller echoes it in MotorCommand.sample).
uint64 sample
int32[] counts
