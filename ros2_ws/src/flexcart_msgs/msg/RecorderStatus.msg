# What the bag recorder records, for the launcher (flexcart_tools.graph.watcher): the topics it
# subscribed to, and those of them with a publisher matched (the launcher starts the run once
# motor_command is). Published on recorder_status (reliable, transient local, depth 1) once
# subscribed and at every new match.
string[] topics
string[] matched
