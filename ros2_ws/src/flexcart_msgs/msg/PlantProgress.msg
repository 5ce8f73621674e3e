# How far the plant's run is, for the launcher that follows it (flexcart_tools.graph.watcher).
# Published on plant_progress (reliable, transient local, depth 1: a late reader gets the latest)
# when the run starts (sample 0 out; in lockstep: answered, the loop is closed), every 0.5 s wall
# while it runs, and at the run's last sample.
uint64 sample
# Simulated time of that sample (s): sample / rate.
float64 time
# True at the last sample of the run (the plant then waits for acknowledgements and exits).
bool finished
