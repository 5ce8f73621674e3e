"""A node's deadline misses on `diagnostics` (diagnostic_msgs/DiagnosticArray, common_interfaces).

The ROS convention (diagnostic_updater, ros2_control): every second a node publishes a
DiagnosticStatus per thing it watches, level OK / WARN / ERROR, a one-line message and key-value
pairs. Here one status per node, "<node>: deadlines", whose values are the node's counters of
missed deadlines since it started (cumulative, so the last message of a bag has the run's totals)
and how the process is scheduled. The level is WARN while a counter grew since the previous
message, OK otherwise. The topic is relative like the rig's others: `/diagnostics` in the root
namespace, `/rig2/diagnostics` for a rig in /rig2 (two rigs' statuses never mix).
"""
from __future__ import annotations

import time
from typing import Callable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.qos import QoSProfile, ReliabilityPolicy

DIAGNOSTICS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
PERIOD = 1.0            # s (steady clock) between messages: diagnostic_updater's default rate
HARDWARE_ID = 'flexcart: simulated Quanser IP02 + LFJ'


class DeadlineDiagnostics:
    """counters(): {name: count} of the node's deadline misses (cumulative); info: constant
    key-values (the scheduling); stamp_ns(): the stamp of a message (the node's time), None while
    the node has no time yet (lockstep before its first sample: a report stamped 0 then would
    reach the bag after samples with later stamps, out of order); such periodic reports are left
    out, the final one is sent in any case. A periodic report is also left out while no reader is
    matched: the first report a reader gets then counts every miss since the node started."""

    def __init__(self, node, counters: Callable[[], dict], stamp_ns: Callable[[], int],
                 info: dict | None = None, period: float = PERIOD, refusals: Callable[[], dict] | None = None):
        self.node = node
        self.counters = counters
        self.refusals = refusals     # {name: count} of input refused so far: reported, not a deadline miss
        self.stamp_ns = stamp_ns
        self.info = dict(info or {})
        self.previous: dict = {}
        self.name = f'{node.get_name()}: deadlines'
        self.pub = node.create_publisher(DiagnosticArray, 'diagnostics', DIAGNOSTICS_QOS)
        self.timer = node.create_timer(period, self.publish, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def status(self) -> DiagnosticStatus:
        counts = {k: int(v) for k, v in self.counters().items()}
        grown = {k: v - self.previous.get(k, 0) for k, v in counts.items() if v > self.previous.get(k, 0)}
        self.previous = counts
        st = DiagnosticStatus(name=self.name, hardware_id=HARDWARE_ID)
        if grown:
            st.level = DiagnosticStatus.WARN
            st.message = 'missed since the last report: ' + ', '.join(f'{v} {k.replace("_", " ")}'
                                                                         for k, v in grown.items())
        else:
            st.level = DiagnosticStatus.OK
            st.message = 'no deadline missed since the last report'
        refused = self.refusals() if self.refusals is not None else {}
        st.values = ([KeyValue(key=k, value=str(v)) for k, v in counts.items()]
                     + [KeyValue(key=k, value=str(int(v))) for k, v in refused.items()]
                     + [KeyValue(key=k, value=str(v)) for k, v in self.info.items()])
        return st

    def publish(self, final: bool = False) -> None:
        stamp = self.stamp_ns()
        if stamp is None and not final:
            return
        if not final and self.pub.get_subscription_count() == 0:
            # No reader matched by this writer's own count (a match's two sides are discovered
            # apart: the recorder may count itself matched already). Such a report reaches no bag,
            # so it is not sent, and the next one covers its misses in "missed since the last report".
            return
        msg = DiagnosticArray()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp or 0), 1_000_000_000)
        msg.status = [self.status()]
        self.pub.publish(msg)

    def finish(self, timeout: float = 0.5) -> None:
        """The run's totals, once more at the end, acknowledged by the readers (the recorder)
        before the node goes."""
        from rclpy.duration import Duration
        self.timer.cancel()
        self.publish(final=True)
        self.pub.wait_for_all_acked(Duration(seconds=timeout))


def system_time_ns() -> int:
    return time.time_ns()
