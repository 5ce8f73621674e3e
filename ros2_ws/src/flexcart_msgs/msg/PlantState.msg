# Ground truth of the simulated rig, for analysis only. A controller must never use it:
# on the real rig it does not exist.
std_msgs/Header header
uint64 sample
# Cart positions (m) and velocities (m/s), index 0 the active cart, last the passive cart.
float64[] position
float64[] velocity
# Armature current (A).
float64 current
# Voltage at the motor terminals after D/A quantization, amplifier gain and saturation (V).
float64 voltage
# Electrical power drawn by the motor, voltage * current (W).
float64 power
# The last commanded voltage as received, before D/A and saturation (V); 0 after a timeout.
float64 commanded_voltage
# True where a cart rests against an end stop of the travel.
bool[] at_end_stop
# True while the last command is older than command_timeout and the amplifier is held at 0 V.
bool command_timed_out
# MotorCommand messages refused so far, for any reason (= foreign + implausible).
uint32 rejected_commands
# --- safety (issue 13) ---
# Refused because another writer owns the motor (the first source heard; see README, safety).
uint32 foreign_commands
# Refused as implausible: NaN/inf, beyond the D/A range (+-dac_range), header stamp negative,
# before the plant started or in the future (realtime).
uint32 implausible_commands
# The command applied over the step that led to this sample: its MotorCommand.sample, and its
# age (s) at this sample by its header stamp (this sample's stamp minus the command's).
# -1 / NaN when none is applied (no command yet, or timed out: 0 V).
int64 command_sample
float64 command_age
