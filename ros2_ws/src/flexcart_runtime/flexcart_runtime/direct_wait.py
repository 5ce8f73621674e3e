"""Wait for one subscription's next message outside the executor (the lockstep fast path).

Why: in lockstep the plant and the controller hand one message back and forth per controller
tick, and most of each hand-off was rclpy's executor, not the middleware. Every
`spin_once` rebuilds a wait set with all of the node's entities (six parameter services, the
parameter-event publisher, timers, the /clock subscription) in Python and runs the callback
through a task: about 0.1-0.3 ms per wake-up, measured with cProfile in both nodes, against
~0.04 ms for the wait itself. This helper waits on a wait set holding only the one subscription
(and the SIGINT guard condition), as `rclpy.wait_for_message` does, and takes the message
itself. The nodes use it only inside a callback of that subscription, for a bounded wall-time
slice, then return to the executor, which goes on serving timers, parameters and /clock.
Only a node alone in its executor does this (`alone_in_executor`): nodes composed into one
executor (the node tests do that) would otherwise wait for each other until the slice ends.
"""
from __future__ import annotations

import os
import time

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerGuardCondition


# FLEXCART_DIRECT_WAIT=0 turns the fast path off (bench/bench_graph.py compares the executors
# without it); read once, at import. The composed graph's process sets it False too.
ENABLED = os.environ.get('FLEXCART_DIRECT_WAIT', '1') != '0'


def alone_in_executor(node) -> bool:
    """True when `node` is the only node its executor serves (the node executables)."""
    if not ENABLED:
        return False
    executor = node.executor
    return executor is not None and executor.get_nodes() == [node]


class DirectWait:
    """take(timeout_s) -> the next message of `subscription`, or None (timeout or SIGINT)."""

    def __init__(self, node, subscription):
        self._sub = subscription
        self._context = node.context
        self._sigint = SignalHandlerGuardCondition(context=node.context)
        # One wait set for all waits, not one per hand-off (no measurable difference either way
        # in the lockstep speed here); each wait holds the context, and destroy() finalizes the
        # wait set before the node goes. (The node executables shut the context down only after
        # destroying the node: node_main.py.)
        # 1 subscription, 1 guard condition, no timers/clients/services/events.
        self._wait_set = _rclpy.WaitSet(1, 1, 0, 0, 0, 0, node.context.handle)

    def _take(self):
        try:
            with self._sub.handle:
                got = self._sub.handle.take_message(self._sub.msg_type, self._sub.raw)
        except RuntimeError:
            # Ctrl-C shuts the context down from the signal handler; a take under way then fails
            # ("Unable to convert call argument"): that is the stop, not an error.
            if self._context.ok():
                raise
            return None
        return None if got is None else got[0]

    def take(self, timeout_s: float):
        msg = self._take()             # already queued: no wait at all
        if msg is not None or timeout_s <= 0 or not self._context.ok():
            return msg
        ws = self._wait_set
        with self._sub.handle, self._sigint.handle, self._context.handle:
            ws.clear_entities()
            ws.add_subscription(self._sub.handle)
            ws.add_guard_condition(self._sigint.handle)
            ws.wait(int(timeout_s * 1e9))
            if self._sigint.handle.pointer in ws.get_ready_entities('guard_condition'):
                return None            # Ctrl-C: let the executor see the shutdown
            if self._sub.handle.pointer not in ws.get_ready_entities('subscription'):
                return None
        return self._take()

    def take_until(self, deadline: float, handle) -> None:
        """handle(msg) for every message that arrives before `deadline` (time.monotonic());
        returns at the deadline, or at once on Ctrl-C."""
        while (left := deadline - time.monotonic()) > 0:
            msg = self.take(left)
            if msg is None:
                return
            handle(msg)

    def destroy(self) -> None:
        self._wait_set.destroy_when_not_in_use()
        self._sigint.destroy()
