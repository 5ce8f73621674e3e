# The controller's output: the voltage it asks the amplifier to put on the motor (V).
# The plant applies D/A quantization, amplifier gain and the supply limit to it.
std_msgs/Header header
float64 voltage
# The EncoderCounts.sample this command was computed from. In lockstep mode the plant waits
# for the command answering its latest controller-tick sample before it advances.
uint64 sample
