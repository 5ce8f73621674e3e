"""The process main of the node executables (plant_node, pd_controller).

Signals: a SIGINT/SIGTERM only sets a flag here (node_entry.record_signals; the executables
enter through node_entry, which took the signals over before the imports); the spin loop ends
within one spin_once (0.1 s) or one fast-path slice (20 ms), then the node is destroyed and
rclpy shut down, in that order. rclpy's own handler shuts the context down from inside the signal handler instead, under
whatever the node is doing: a callback publishing or taking at that moment failed (RCLError
"publisher's context is invalid", RuntimeError "Unable to convert call argument") and
destroying the node afterwards crashed in destroy_publisher (SIGSEGV) about once in 25 stops.

Executor: rclpy.executors.SingleThreadedExecutor (make_executor; FLEXCART_EXECUTOR=events for
rclpy.experimental.EventsExecutor, except for a node with sim-time timers, which it mishandles:
those get the SingleThreadedExecutor, sim_time_timers). Start gate: under the launcher the plant
may wait before it spins (wait_start_gate). Before that, a realtime node's process gets its
real-time scheduling (apply_realtime_scheduling, flexcart_runtime.realtime) and the interpreter's
start-up objects are frozen out of the garbage collector's reach.
"""
from __future__ import annotations

import ast
import gc
import os
import select
import sys
import tempfile

import rclpy
from rclpy.clock import ClockType
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerOptions

from .data_qos import publish_failure
from .node_entry import record_signals
from .node_params import NodeConfigError


EXECUTORS = ('events', 'single')
# The SingleThreadedExecutor by default: in lockstep the hand-off goes through the direct-wait
# fast path, and the EventsExecutor was no faster as a rule (alternated recorded runs, README
# Decisions: 1.078x one hour, 0.976x and 0.941x the next; with 2 busy loops 0.853x and 0.987x).
DEFAULT_EXECUTOR = 'single'


def sim_time_timers(node) -> bool:
    """True when `node` runs with use_sim_time and has a timer on its ROS clock: rclpy 7.1.6's
    EventsExecutor mishandles those (a 10 ms sim-time timer fired every executor round, then
    with gaps of up to 20 s of sim time; upstream, rclcpp's EventsExecutor is documented not to
    support the simulation clock). The project's nodes time with steady-clock timers only."""
    try:
        sim = bool(node.get_parameter('use_sim_time').value)
    except Exception:  # not declared: no sim time
        return False
    return sim and any(t.clock.clock_type == ClockType.ROS_TIME for t in node.timers)


def make_executor(kind: str | None = None, node=None):
    """The executor the node executables spin: FLEXCART_EXECUTOR = 'single' (default,
    rclpy.executors.SingleThreadedExecutor) or 'events' (rclpy.experimental.EventsExecutor).
    A node with sim-time timers (sim_time_timers) gets the SingleThreadedExecutor."""
    kind = kind or os.environ.get('FLEXCART_EXECUTOR') or DEFAULT_EXECUTOR
    if kind not in EXECUTORS:
        raise NodeConfigError(f'FLEXCART_EXECUTOR must be one of {", ".join(EXECUTORS)}, got {kind!r}')
    if kind == 'events' and node is not None and sim_time_timers(node):
        node.get_logger().info('sim-time timers: spinning a SingleThreadedExecutor, not the EventsExecutor')
        kind = 'single'
    context = None if node is None else node.context
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    from rclpy.experimental import EventsExecutor
    return EventsExecutor(context=context)


START_GATE = 'FLEXCART_START_GATE'


def wait_start_gate(stop) -> bool:
    """With FLEXCART_START_GATE=<fd> (set by the launcher), wait until a byte arrives on that
    pipe before the node spins: the launcher starts every process at once, and opens the gate of
    the plant when the recorder has matched what it must record (the node is created meanwhile,
    so its imports and discovery overlap the others'). False when stopped (a signal) or when the
    launcher went away (end of file) before opening it."""
    fd = os.environ.pop(START_GATE, None)
    if not fd:
        return True
    fd = int(fd)
    try:
        while not stop:
            ready, _, _ = select.select([fd], [], [], 0.1)
            if ready:
                return os.read(fd, 1) != b''
        return False
    finally:
        os.close(fd)


def apply_realtime_scheduling(node) -> None:
    """The node's realtime_scheduling (priority, lock_memory, cpu_latency_us, cpu_affinity), when it has one,
    for this whole process (flexcart_runtime.realtime); what it got in node.scheduling and in its
    diagnostics."""
    wanted = getattr(node, 'realtime_scheduling', None)
    if not wanted:
        return
    from . import realtime
    priority, lock, latency, cpus = wanted
    node.scheduling = realtime.apply(priority, lock, logger=node.get_logger(), cpu_latency_us=latency,
                                     cpu_affinity=cpus)
    diagnostics = getattr(node, 'diagnostics', None)
    if diagnostics is not None:
        diagnostics.info['scheduling'] = node.scheduling.summary()


def init_rclpy(args) -> str | None:
    """rclpy.init; None, or one line saying what rcl could not parse in --ros-args.

    rcl logs its own "Failed to parse global arguments" to stderr first: what it writes during
    init is held back and written out only when init succeeds, so a refusal is one line."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        except _rclpy.UnknownROSArgsError as exc:
            return f'unknown ROS argument {_unknown_arguments(exc)}'
        except _rclpy.RCLError as exc:
            text = str(exc).removeprefix('failed to initialize rcl: ')
            return 'bad ROS arguments: ' + ' '.join(text.split(', at /')[0].split())
        else:
            held.seek(0)
            os.write(saved, held.read())
            return None
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _unknown_arguments(exc) -> str:
    # rclpy gives the list as its repr, "['--bogus']"
    try:
        names = ast.literal_eval(str(exc))
    except (ValueError, SyntaxError):
        return str(exc)
    return ', '.join(map(str, names)) if isinstance(names, list) else str(names)


def run_node(factory, prog: str, args=None) -> int:
    """Create the node with factory() and spin it until a signal or node.finished; exit code."""
    stop = record_signals()     # also when started as `python -m` (not through node_entry)
    if stop:
        return 0
    error = init_rclpy(args)
    if error is not None:
        print(f'{prog}: error: {error}', file=sys.stderr, flush=True)
        return 2
    node = executor = None
    try:
        try:
            node = factory()
            executor = make_executor(node=node)
        except NodeConfigError as exc:
            print(f'{prog}: error: {exc}', file=sys.stderr, flush=True)
            return 2
        executor.add_node(node)
        node.get_logger().info(f'spun by {type(executor).__name__}')
        apply_realtime_scheduling(node)
        # Everything the imports and the set-up made is kept for good: a full collection of it
        # cost ~14 ms (50,000 objects: rclpy, numpy, scipy then), a stall of 14 plant samples each
        # time the interpreter decides to run one; frozen, the collector scans only new objects.
        gc.collect()
        gc.freeze()
        if not wait_start_gate(stop):
            return 0
        finished = getattr(node, 'finished', None)   # the plant ends after `duration`
        # spin_once in a loop, not spin_until_future_complete: with a 1 kHz timer the latter grows
        # the process by ~12 MiB/min in rclpy 7.1.6 (measured by bench/bench_soak.py; a bare 1 kHz
        # timer node: +3.0 MiB in 15 s with it, +0.0 MiB with spin_once).
        try:
            while not stop and rclpy.ok() and not (finished is not None and finished.done()):
                executor.spin_once(timeout_sec=0.1)
        except _rclpy.RCLError as exc:
            reason = publish_failure(exc)
            if reason is None:
                raise
            print(f'{prog}: error: {reason}', file=sys.stderr, flush=True)
            return 3
        if finished is not None and finished.done():
            return int(finished.result() or 0)
        return 0
    finally:
        if executor is not None:
            # Before the node goes: the EventsExecutor holds callbacks on the node's entities.
            if node is not None:
                executor.remove_node(node)
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
