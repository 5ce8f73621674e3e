"""The QoS of the rig's data writers (encoder, plant_state, /clock, motor_command), by mode.

Realtime: reliable keep-last. A motor driver never waits for a reader; a reader that falls more
than `depth` samples behind loses the oldest.

Lockstep: reliable keep-all. A lockstep run is a simulation, and it waits for its slowest reliable
reader: a sample a reader (the recorder) has not acknowledged stays in the writer until it has.
With keep-last 1000 a recorder starved on a loaded machine lost 257 plant_state samples of a run
(its socket buffer overflowed, and the writer had dropped the samples before the repair asked
for them). Once LOCKSTEP_UNACKNOWLEDGED samples are unacknowledged, publish() blocks until a
reader catches up, at most the writer's max_blocking_time (LOCKSTEP_BLOCKING_S in the Fast DDS
profile the launcher and `flexcart env` give the nodes; Fast DDS's default is 0.1 s), and then
fails: run_node ends the node with one line (publish_failure). Readers that keep the last N
(the controller, a scope) or take best-effort acknowledge what they receive and never hold it up.
"""
from __future__ import annotations

from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

LOCKSTEP_UNACKNOWLEDGED = 5000      # Fast DDS's default resource limit (max_samples) of a keep-all writer
LOCKSTEP_BLOCKING_S = 5.0           # s, the flexcart profile's max_blocking_time of a writer


def data_qos(mode: str, depth: int) -> QoSProfile:
    """The data writers' QoS in `mode` ('lockstep': keep-all; otherwise keep-last `depth`)."""
    if mode == 'lockstep':
        return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)


def publish_failure(exc: BaseException) -> str | None:
    """The one-line reason for a failed publish() (rmw 'cannot publish data'), None for others."""
    text = str(exc)
    if 'cannot publish data' not in text:
        return None
    return (f'a message could not be published: a reliable reader has not acknowledged the last '
            f'{LOCKSTEP_UNACKNOWLEDGED} messages of a keep-all (lockstep) writer within its blocking '
            f'time (a stalled or stopped recorder?) ({text.splitlines()[0].split(", at ")[0]})')
