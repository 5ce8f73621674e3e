"""The composed lockstep graph's process: plant, PD controller and recorder as nodes of one
process and one executor, talking over their topics (the launcher's side: composed.py).

The nodes are the project's own (flexcart_plant.plant_node.PlantNode,
flexcart_controller.pd_node.PDControllerNode, flexcart_recorder.recorder.Recorder), created with
the very `--ros-args` the separate-process run gives the executables and the recorder's own
command line (recorder.options), so their parameters and the bag's custom data are the same.
Deliveries stay on the wire (one DDS participant: Fast DDS delivers between its own endpoints
without a socket), so the bag holds what went over the topics, message for message the bag of the
separate-process run. The nodes share the executor, so neither uses its direct-wait fast path
(flexcart_runtime.direct_wait.alone_in_executor).

The recorder's node is in no executor, as in its own process: its raw keep-all subscriptions are
taken by the recorder itself (an executor would take them and run their empty callbacks). A
small node of this process, `flexcart_composed`, drives it: a steady-clock timer every 5 ms
(RECORDER_POLL_PERIOD) calls Recorder.poll() (the step the process recorder's record() loop
repeats), and the same node follows plant_progress and recorder_status as the launcher's watcher
does, reporting them on the event stream (fd 1, JSON lines of watcher.Watch; everything else this
process prints goes to stderr, the log).

End: the plant's last sample answered (PlantNode.finished), or SIGINT/SIGTERM (a flag, seen
within one poll period). Then, writers before their reader as the launcher stops processes: the
controller is destroyed (its final diagnostics, its commands acknowledged), then the plant, then
the recorder drains and closes the bag (`recording: complete`). Exit 0; 2 with one error line
naming the node when a node's parameters are bad or the bag cannot be written.
"""
from __future__ import annotations

import gc
import json
import os
import sys
import time
import traceback

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from flexcart_msgs.msg import PlantProgress, RecorderStatus
from flexcart_runtime import direct_wait
from flexcart_runtime.node_entry import record_signals
from flexcart_runtime.node_main import apply_realtime_scheduling
from flexcart_runtime.node_params import NodeConfigError

EXECUTORS = ('events', 'single')
STATUS_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
SPIN_SLICE = 1.0      # s of one spin_until_future_complete call (the end comes through the future)
FOLLOW_TIMEOUT = 1.0  # s wall the last progress message may take to reach the driver after the end
# s between the recorder's takes here (the driver's timer), a quarter of the recorder process's
# 20 ms: in one process every publish is on the one thread, and Fast DDS's delivery costs more the
# more the reader holds untaken (a publish 1.9 us with 10 queued, 2.7 us with 400, 3.7 us with
# 1000). Alternated recorded composed runs: 1.08x (faster in 6 of 6); the recorder process's
# period made no difference there (3 of 6), so it keeps its fewer wake-ups.
RECORDER_POLL_PERIOD = 0.005
IDLE_POLL_PERIOD = 0.02  # s, the driver's timer without a recorder: the stop flag, the following


class Failed(Exception):
    """A node that cannot run: (node name, one-line reason)."""

    def __init__(self, node: str, message: str):
        super().__init__(message)
        self.node = node


def _make_executor(kind: str, context):
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor(context=context)


class _Driver(Node):
    """The composed process's own node: the recorder's poll timer, the stop flag, and what the
    launcher follows (plant_progress, recorder_status) as event lines."""

    def __init__(self, say, stop, done: Future, recorder, poll_period: float, namespace: str, context=None):
        super().__init__('flexcart_composed', namespace=namespace or None, start_parameter_services=False,
                         context=context)
        self.say, self.stop, self.done, self.recorder = say, stop, done, recorder
        self.write_error = None
        self.following = False
        self.finished_seen = False         # the plant's final progress message went out to the launcher
        self.progress = self.create_subscription(PlantProgress, 'plant_progress', self._on_progress, STATUS_QOS)
        self.create_subscription(RecorderStatus, 'recorder_status', lambda m: say(
            event='recorder', topics=list(m.topics), matched=list(m.matched)), STATUS_QOS)
        self.timer = self.create_timer(poll_period, self._on_timer, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _on_progress(self, m) -> None:
        if not self.following:
            # A progress message proves the match; the timer may not have looked yet, and the
            # launcher times the run from "following" (composed.py): it must come first.
            self.following = True
            self.say(event='following')
        self.finished_seen = self.finished_seen or bool(m.finished)
        self.say(event='progress', sample=int(m.sample), time=float(m.time), finished=bool(m.finished))

    def _on_timer(self) -> None:
        if self.stop and not self.done.done():
            self.done.set_result('stopped')
        if not self.following and self.progress.get_publisher_count() > 0:
            self.following = True
            self.say(event='following')
        if self.recorder is not None and self.write_error is None:
            from flexcart_recorder.recorder import WRITE_ERRORS
            try:
                self.recorder.poll()
            except WRITE_ERRORS as exc:
                self.write_error = exc
                if not self.done.done():
                    self.done.set_result('recorder')


class ComposedGraph:
    """The nodes, the executor, the run and the ordered end. spec: see composed.composed_spec."""

    def __init__(self, spec: dict, say, stop):
        self.spec, self.say, self.stop = spec, say, stop
        self.recorder = self.recorder_node = self.rec_args = None
        self.controller = self.plant = self.driver = self.executor = None
        self.done = Future()

    def _create_recorder(self) -> None:
        from flexcart_recorder.bag import BagWriter
        from flexcart_recorder.recorder import Recorder, options
        try:
            args, meta = options(self.spec['recorder'])
        except ValueError as exc:
            raise Failed('recorder', f'recorder: error: {exc}') from None
        self.rec_args = args
        self.recorder_node = Node('flexcart_recorder', namespace=args.namespace or None)
        try:
            writer = BagWriter(args.bag, meta, args.storage)
        except OSError as exc:
            raise Failed('recorder', f'recorder: error: cannot create {args.bag}: {exc}') from None
        self.recorder = Recorder(self.recorder_node, writer, args.topics)
        self.recorder.start(args.flush_interval)
        self.say(event='node', name='recorder')

    def _create(self) -> None:
        """Recorder first (its readers exist before anything is sent), controller, plant, as the
        launcher starts the processes; the plant waits for its readers, the controller for its."""
        from flexcart_controller.pd_node import PDControllerNode
        from flexcart_plant.plant_node import PlantNode
        if self.spec.get('recorder') is not None:
            self._create_recorder()
        for name, cls, prog in (('controller', PDControllerNode, 'pd_controller'), ('plant', PlantNode, 'plant_node')):
            try:
                node = cls(cli_args=list(self.spec[name]))
            except NodeConfigError as exc:
                raise Failed(name, f'{prog}: error: {exc}') from None
            except rclpy.exceptions.ParameterException as exc:
                raise Failed(name, f'{prog}: error: {exc}') from None
            setattr(self, name, node)
            self.say(event='node', name=name)
        self.plant.finished.add_done_callback(lambda _f: self.done.done() or self.done.set_result('finished'))
        poll = RECORDER_POLL_PERIOD if self.recorder is not None else IDLE_POLL_PERIOD
        self.driver = _Driver(self.say, self.stop, self.done, self.recorder, poll, self.spec.get('namespace', ''))

    def _spin(self) -> str:
        """Spin until the end; why it ended ('finished', 'stopped', 'recorder')."""
        self.executor = _make_executor(self.spec.get('executor', 'events'), None)
        for node in (self.controller, self.plant, self.driver):
            self.executor.add_node(node)
        # As node_main: the plant's CPU wake-up latency request (its cpu_latency_us; in lockstep the
        # only part of its scheduling it asks for), and what the imports and the set-up made kept
        # out of the collector's scans.
        apply_realtime_scheduling(self.plant)
        gc.collect()
        gc.freeze()
        while not self.done.done():
            self.executor.spin_until_future_complete(self.done, timeout_sec=SPIN_SLICE)
        if self.done.result() == 'finished':
            # The plant's final progress message was published just before it finished: its
            # delivery to the driver (and so the launcher's "finished") is still in the executor.
            end = time.monotonic() + FOLLOW_TIMEOUT
            while not self.driver.finished_seen and time.monotonic() < end:
                self.executor.spin_once(timeout_sec=0.01)
        return self.done.result()

    def _end(self) -> int:
        """Writers first, their reader last; the exit status."""
        from flexcart_recorder.recorder import WRITE_ERRORS, say_closed, write_failed
        executor, self.executor = self.executor, None
        if executor is not None:
            for node in (self.controller, self.plant, self.driver):
                if node is not None:          # a stop during _create leaves some uncreated
                    executor.remove_node(node)
            executor.shutdown()
        for name in ('controller', 'plant', 'driver'):
            node = getattr(self, name)
            setattr(self, name, None)
            if node is not None:
                if self.recorder is not None and self._driver_error is None:
                    # What the queues hold, taken while this node's writers still exist: a topic's
                    # QoS is looked up at its first message, and the nodes' final diagnostics
                    # (/diagnostics' first messages in a composed run) came after the nodes had
                    # gone, so the bag had no QoS for it and the lookup waited 2 x 0.5 s for it.
                    self.recorder.take_all()
                node.destroy_node()
        if self.recorder is None:
            return 0
        recorder, bag = self.recorder, self.rec_args.bag
        error = self._driver_error
        if error is None:
            try:
                recorder.drain_and_close()
            except WRITE_ERRORS as exc:
                error = exc
        if error is not None:
            write_failed(recorder.writer, bag, error)
            raise Failed('recorder', f'recorder: error: writing {bag} failed ({type(error).__name__}: {error})')
        say_closed(recorder, bag)
        return 0

    def run(self) -> int:
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        self._driver_error = None
        try:
            try:
                self._create()
                if self.stop:
                    # Stopped during the start-up: what the recorder has is still closed into a
                    # bag (it was left a file of 58 bytes without an index).
                    return self._end()
                raised = None
                try:
                    self._spin()
                except Exception as exc:  # a callback raised: the bag is closed all the same
                    raised = exc
                self._driver_error = self.driver.write_error
                status = self._end()
                if raised is not None:
                    raise raised
                return status
            except Failed as exc:
                print(str(exc), file=sys.stderr, flush=True)
                self.say(event='failed', node=exc.node, message=str(exc))
                return 2
        finally:
            self._destroy_rest()
            rclpy.try_shutdown()

    def _destroy_rest(self) -> None:
        if self.executor is not None:     # before the nodes: it holds callbacks on their entities
            for node in (self.controller, self.plant, self.driver):
                if node is not None:
                    self.executor.remove_node(node)
            self.executor.shutdown()
        for node in (self.controller, self.plant, self.driver, self.recorder_node):
            if node is not None:
                node.destroy_node()


def _event_stream():
    """say(**event): a JSON line on the launcher's pipe (fd 1 as started); from here on this
    process's own stdout goes to stderr (the log), so nothing else lands among the events."""
    pipe = os.fdopen(os.dup(1), 'w', buffering=1)
    os.dup2(2, 1)

    def say(**event) -> None:
        pipe.write(json.dumps(event) + '\n')
        pipe.flush()
    return say


def main(argv=None) -> int:
    """`python -m flexcart_tools.graph.composed SPEC_JSON` (started by the launcher)."""
    stop = record_signals()
    argv = sys.argv[1:] if argv is None else argv
    try:
        spec = json.loads(argv[0])
        if spec.get('executor', 'events') not in EXECUTORS:
            raise ValueError(f'executor must be one of {", ".join(EXECUTORS)}')
    except (IndexError, ValueError, AttributeError) as exc:
        print(f'composed graph: error: bad spec ({exc})', file=sys.stderr)
        return 2
    say = _event_stream()
    # Every node of this process shares the one executor: none is alone in it, and none takes the
    # direct-wait fast path. Said once here instead of asked (executor.get_nodes()) at every
    # sample: that question was ~3 % of a composed tick.
    direct_wait.ENABLED = False
    try:
        return ComposedGraph(spec, say, stop).run()
    except Exception as exc:  # a callback raised: one line for the launcher, the stack in the log
        traceback.print_exc()
        say(event='failed', node='composed graph', message=f'{type(exc).__name__}: {exc}')
        return 1
