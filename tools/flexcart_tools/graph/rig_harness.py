"""The lockstep rig for a user's controller node, in one process and one executor (the ROS half).

    rig = FlexcartRig()                      # own rclpy Context on a ROS domain of its own
    node = MyController(context=rig.context) # any rclpy Node: encoder in, motor_command out
    rig.add_node(node)
    run = rig.run(5.0, initial_position=0.0) # plant parameters as keyword arguments
    rig.close()

`run()` composes the project's PlantNode (lockstep, duration = seconds, a node name of its own
per run) and a recorder node with the user's nodes in one executor (an rclpy EventsExecutor by
default, made at the first run and kept; `executor='single'` for the SingleThreadedExecutor),
spun in a thread of its own; they talk over the real topics (`encoder`, `/clock`,
`motor_command`). The nodes share the executor, so neither node's direct_wait fast path is used. The plant publishes each controller-tick sample k
and waits for the MotorCommand with sample == k, so the run is deterministic whatever the wall
clock does. The recorder takes what went over the wire (every EncoderCounts and MotorCommand raw,
in batches: what the user's node saw and sent) and the ground truth from the plant itself (its
sample observer: the values PlantState carries, without packing and sending 1000 messages a second
that only the rig would read; plant_state is still published to any node that subscribes it);
`rig_run.assemble_run` turns it into numpy arrays (`rig_run.RigRun`).

Failures are RigError with one line, never a hang:
- a controller that does not answer a controller-tick sample within `answer_timeout` s wall
  (default ANSWER_TIMEOUT) fails the run naming that sample (the executor runs in a thread of
  its own, so even a callback that never returns cannot hang the test);
- the plant not starting within START_TIMEOUT (nobody subscribes `encoder`);
- no node, or more than one, publishing `motor_command` (the plant takes one commanding node),
  or another `encoder` publisher on the domain (cross-talk from another graph);
- a plant parameter the plant does not have, or a bad value (the plant's own one-line message).

Isolation: each FlexcartRig has its own Context, initialised on a random ROS domain in
DOMAIN_RANGE (or the one given), with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST for it, so
parallel test processes and other graphs on the machine do not cross-talk; the publisher checks
above catch the rare domain collision instead of mixing two graphs.
"""
from __future__ import annotations

import math
import os
import random
import struct
import threading
import time

import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future

from flexcart_msgs.msg import EncoderCounts, MotorCommand
from rosgraph_msgs.msg import Clock

from flexcart_runtime.node_params import NodeConfigError
from flexcart_plant.plant_node import PlantNode

from ..bags import command_layout, decode_encoder, encoder_layout
from .rig_run import RigError, Watch, assemble_run

ANSWER_TIMEOUT = 2.0     # s wall a controller may take to answer one controller-tick sample
START_TIMEOUT = 5.0      # s wall for the plant to see its readers and publish sample 0
DRAIN_TIMEOUT = 2.0      # s wall for the last messages to reach the recorder after the plant ends
JOIN_TIMEOUT = 2.0       # s wall for the executor thread to stop after a failed run
POLL = 0.01              # s between the watchdog's looks at the handshake
# Away from domain 0, from the launcher's graphs (`flexcart run`: 20..101) and from the test
# suite's own processes (100..199); a domain with another participant on it is skipped.
DOMAIN_RANGE = (200, 232)
DOMAIN_TRIES = 6         # domains tried before giving up
DOMAIN_PROBE = 0.2       # s wall of listening for other participants on a new domain
# Plant parameters the rig sets itself.
RIG_OWNED = {'mode': 'lockstep', 'duration': None, 'wait_subscribers': 2, 'progress': False}
# Plant parameters declared as integers (every other number is passed as a float).
INT_PARAMS = {'n_carts', 'rng_seed', 'encoder_delay_samples', 'encoder_bits', 'dac_bits'}
# The recorder's raw readers of encoder and motor_command: keep-all, nothing is lost between takes.
TAP_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL)
TAKE_PERIOD = 0.01       # s between the recorder's takes of its raw queues

EXECUTORS = ('events', 'single')


def pick_domain_id() -> int:
    return random.SystemRandom().randint(*DOMAIN_RANGE)


def _make_executor(kind: str, context):
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind == 'single':
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
    raise ValueError(f'executor must be one of {", ".join(EXECUTORS)}, got {kind!r}')


def _ros_value(name, value):
    """A Python/numpy value as the plant parameter's type (floats unless declared integer)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, (list, tuple)):
        if name in INT_PARAMS:
            return [_integer(name, v) for v in value]
        return [float(v) for v in value]
    if isinstance(value, bool) or isinstance(value, str):
        return value
    if isinstance(value, (int, float)):
        return _integer(name, value) if name in INT_PARAMS else float(value)
    raise RigError(f'plant parameter {name}: unsupported value {value!r}')


def _integer(name, value) -> int:
    # int(2.5) is 2: a plant of 2 carts for n_carts=2.5, without a word
    if isinstance(value, float) and not value.is_integer():
        raise RigError(f'plant: parameter {name}: expected an integer, got {value!r}')
    return int(value)


def _init_context(domain_id: int):
    context = rclpy.context.Context()
    saved = os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # read by rcl at init
    try:
        rclpy.init(context=context, domain_id=domain_id)
    finally:
        if saved is None:
            os.environ.pop('ROS_AUTOMATIC_DISCOVERY_RANGE', None)
        else:
            os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = saved
    return context


def _foreign_nodes(context) -> list[str]:
    """Names of nodes of other participants seen on the context's domain within DOMAIN_PROBE s."""
    probe = Node('flexcart_rig_probe', context=context, start_parameter_services=False)
    try:
        end = time.monotonic() + DOMAIN_PROBE
        while True:
            names = [n for n, _ in probe.get_node_names_and_namespaces() if n != 'flexcart_rig_probe']
            if names or time.monotonic() >= end:
                return names
            time.sleep(0.01)
    finally:
        probe.destroy_node()


class _Recorder(Node):
    """What the run put on the wire and the plant's ground truth, for rig_run.assemble_run (plain tuples).

    Every EncoderCounts and MotorCommand is read by a keep-all raw subscription on a node of its
    own (`flexcart_rig_tap`) that no executor serves; a 10 ms timer of this node takes them in
    batches (serialized, no message objects). Taken one callback each in the executor they cost a
    quarter of a run's wall time (measured: a 5 s run's plant 1.13-1.41 s with them, 0.85-0.94 s
    without). The ground truth comes from the plant's sample observer (on_sample), the values a
    PlantState would carry: packing, sending and taking PlantState were ~10 % of a run's CPU time.
    EncoderCounts are decoded in bulk at the run's end with the bag decoders
    (flexcart_tools.bags); a MotorCommand
    (the user's message: its header's frame_id, the command source, may be any string, so its
    size too) is read at its take, its field offsets cached by size. The watch sees each encoder
    sample and each answer when their batch is taken (at most TAKE_PERIOD late, against answer
    timeouts of seconds)."""

    def __init__(self, context, watch_box):
        super().__init__('flexcart_rig_recorder', context=context, start_parameter_services=False)
        self.truth, self.encoder_raws, self.commands = [], [], []
        self.watch_box = watch_box     # [Watch or None]
        self.tap = Node('flexcart_rig_tap', context=context, start_parameter_services=False)
        self._encoder_raw = self.tap.create_subscription(EncoderCounts, 'encoder', lambda _raw: None, TAP_QOS,
                                                         raw=True)
        self._command_raw = self.tap.create_subscription(MotorCommand, 'motor_command', lambda _raw: None,
                                                         TAP_QOS, raw=True)
        self._sample_offset = {}       # EncoderCounts size -> offset of its sample (CDR, bags.encoder_layout)
        self._command_offsets = {}     # MotorCommand size -> offsets of (sample, voltage) (bags.command_layout)
        self.last_take = time.monotonic()
        self.create_timer(TAKE_PERIOD, self.take)

    def reset(self):
        self.take()                    # what an earlier run left in the queues is not this run's
        self.encoder_raws.clear()
        self.commands = []
        self.truth = []

    def on_sample(self, sample: int, stamp_ns: int, s, timed_out: bool) -> None:
        """The plant's sample observer (PlantNode(sample_observer=...)): one sample's ground truth."""
        self.truth.append((sample, tuple(s.position), tuple(s.velocity), s.voltage, s.current,
                           s.commanded_voltage, timed_out))

    def take(self) -> None:
        """Everything the tap's queues hold; each new encoder sample and answer to the watch."""
        now = self.last_take = time.monotonic()
        seen = len(self.encoder_raws)
        sub = self._encoder_raw
        with sub.handle:
            while (got := sub.handle.take_message(EncoderCounts, True)) is not None:
                self.encoder_raws.append(got[0])
        answered = len(self.commands)
        sub = self._command_raw
        with sub.handle:
            while (got := sub.handle.take_message(MotorCommand, True)) is not None:
                self.commands.append(self._command(got[0]))
        w = self.watch_box[0]
        if w is not None:
            for raw in self.encoder_raws[seen:]:
                w.seen_encoder(self._encoder_sample(raw), now)
            for sample, _ in self.commands[answered:]:   # after the encoders: an answer of this batch
                w.answered(sample)                       # is to a sample of this batch or before

    def _encoder_sample(self, raw: bytes) -> int:
        off = self._sample_offset.get(len(raw))
        if off is None:
            off = self._sample_offset[len(raw)] = 4 + encoder_layout(raw)['sample']
        return int.from_bytes(raw[off:off + 8], 'little')

    def _command(self, raw: bytes) -> tuple[int, float]:
        """(sample, voltage) of a serialized MotorCommand."""
        offsets = self._command_offsets.get(len(raw))
        if offsets is None:
            lay = command_layout(raw)
            offsets = self._command_offsets[len(raw)] = (4 + lay['sample'], 4 + lay['voltage'])
        return (int.from_bytes(raw[offsets[0]:offsets[0] + 8], 'little'),
                struct.unpack_from('<d', raw, offsets[1])[0])

    def states(self) -> list[tuple]:
        """(sample, position, velocity, voltage, current, commanded, timed_out) per plant sample."""
        return list(self.truth)

    def encoders(self) -> list[tuple]:
        """(sample, counts) per EncoderCounts."""
        if not self.encoder_raws:
            return []
        d = decode_encoder(self.encoder_raws)
        return list(zip(d['sample'].tolist(), map(tuple, d['counts'].tolist())))

    def destroy_node(self):
        self.tap.destroy_node()
        super().destroy_node()


class _ClockReader(Node):
    """The /clock reader the plant waits for (wait_subscribers - 1 of them), in no executor: its
    keep-last-1 queue just holds the latest stamp, and the run pays no callback for it."""

    def __init__(self, context):
        super().__init__('flexcart_rig_clock', context=context, start_parameter_services=False)
        self.create_subscription(Clock, '/clock', lambda msg: None,
                                 QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                            history=HistoryPolicy.KEEP_LAST))


class FlexcartRig:
    """A lockstep plant for the user's nodes. See the module docstring."""

    def __init__(self, *, domain_id: int | None = None, executor: str = 'events',
                 answer_timeout: float = ANSWER_TIMEOUT, start_timeout: float = START_TIMEOUT):
        self.domain_id = pick_domain_id() if domain_id is None else int(domain_id)
        self.answer_timeout = float(answer_timeout)
        self.start_timeout = float(start_timeout)
        given = domain_id is not None
        for attempt in range(1 if given else DOMAIN_TRIES):
            if attempt:
                self.domain_id = pick_domain_id()
            self.context = _init_context(self.domain_id)
            foreign = [] if given else _foreign_nodes(self.context)
            if not foreign:
                break
            rclpy.shutdown(context=self.context)
        else:
            raise RigError(f'no free ROS domain in {DOMAIN_RANGE[0]}..{DOMAIN_RANGE[1]} after {DOMAIN_TRIES} tries '
                           f'(last: {self.domain_id}, with node {foreign[0]!r} on it)')
        self.executor_kind = executor
        _make_executor(executor, None) if executor not in EXECUTORS else None
        self.executor = None        # the executor of the latest run (one per run)
        self._watch_box = [None]
        self._in_executor = []
        self.recorder = _Recorder(self.context, self._watch_box)
        self.clock_reader = _ClockReader(self.context)
        self._stop = threading.Event()
        self._done = None
        self.recorder.create_timer(0.01, self._on_stop_timer)
        self.nodes: list[Node] = []
        self.plant: PlantNode | None = None
        self._old_plant_gids: set[bytes] = set()
        self._broken = False        # an executor thread that did not stop (a callback hangs)
        self.runs = 0
        self._failed_runs = 0

    # ------------------------------------------------------------------ user nodes
    def add_node(self, node: Node) -> Node:
        if not isinstance(node, Node):
            raise RigError(f'add_node() takes an rclpy Node, got {type(node).__name__}')
        if node.context is not self.context:
            raise RigError(f'node {node.get_name()!r} was created in another rclpy Context: create it with '
                           'context=flexcart_rig.context')
        if node not in self.nodes:
            self.nodes.append(node)
        return node

    # ------------------------------------------------------------------ a run
    def _make_plant(self, seconds, plant_params) -> PlantNode:
        for name in plant_params:
            if name in RIG_OWNED:
                raise RigError(f'plant parameter {name} is set by the rig (lockstep, duration = the run '
                               'length, the readers it waits for); leave it out')
            if name == 'use_sim_time':   # its start-up watchdog would wait for a /clock it publishes itself
                raise RigError('plant parameter use_sim_time: the lockstep plant owns the time (it publishes '
                               '/clock); leave it out')
        overrides = [Parameter(k, value=_ros_value(k, v)) for k, v in plant_params.items()]
        overrides += [Parameter('mode', value='lockstep'), Parameter('duration', value=float(seconds)),
                      Parameter('wait_subscribers', value=RIG_OWNED['wait_subscribers']),
                      Parameter('progress', value=False)]
        if 'lockstep_timeout' not in plant_params:
            # The rig's own watchdog fails the run first; the plant must not fall back to 0 V.
            overrides.append(Parameter('lockstep_timeout', value=max(60.0, 4 * self.answer_timeout)))
        try:
            # A name of its own per run: the node of an earlier run may not have left the graph yet.
            plant = PlantNode(context=self.context, parameter_overrides=overrides, sample_observer=self.recorder.on_sample,
                              cli_args=['--ros-args', '-r', f'__node:=flexcart_rig_plant_{self.runs + self._failed_runs}'])
        except NodeConfigError as exc:
            raise RigError(f'plant: {exc}') from None
        except rclpy.exceptions.ParameterException as exc:
            raise RigError(f'plant: {exc}') from None
        return plant

    def _check_writers(self, when: str) -> None:
        cmd = self.recorder.get_publishers_info_by_topic('motor_command')
        end = time.monotonic() + 0.5
        while not cmd and time.monotonic() < end:     # a publisher just created may take a moment
            time.sleep(0.01)
            cmd = self.recorder.get_publishers_info_by_topic('motor_command')
        mine = [i for i in cmd if (i.node_name, i.node_namespace) in self._user_names()]
        if not cmd:
            raise RigError('no node publishes motor_command: add your controller with flexcart_rig.add_node(node) '
                           'before run(), and give it a motor_command publisher')
        if len(cmd) > 1:
            names = ', '.join(f'{i.node_namespace.rstrip("/")}/{i.node_name}' for i in cmd)
            raise RigError(f'{len(cmd)} publishers of motor_command ({names}) {when}: the plant takes commands '
                           'from one controller; add exactly one commanding node')
        if not mine:
            i = cmd[0]
            raise RigError(f'motor_command is published by {i.node_name!r}, not by a node added to this rig '
                           f'({when}): another graph on ROS domain {self.domain_id}?')
        # Leaving the graph takes a moment: the encoder publishers of earlier runs' plants may
        # still be listed.
        enc = [i for i in self.recorder.get_publishers_info_by_topic('encoder')
               if bytes(i.endpoint_gid) not in self._old_plant_gids]
        if len(enc) > (1 if self.plant is not None else 0):
            plant = self.plant.get_name() if self.plant is not None else None
            others = ', '.join(f'{i.node_namespace.rstrip("/")}/{i.node_name}' for i in enc if i.node_name != plant)
            raise RigError(f'{len(enc)} publishers of encoder {when} (the rig\'s plant is the only one there '
                           f'should be; also: {others}): another graph or plant on ROS domain {self.domain_id}, '
                           'or a node of yours publishing encoder?')

    def _user_names(self):
        return {(n.get_name(), n.get_namespace()) for n in self.nodes}

    def run(self, seconds: float, *, answer_timeout: float | None = None, **plant_params):
        """Run the lockstep plant for `seconds` of simulated time against the added nodes.

        plant_params: PlantNode parameters (initial_position, masses, encoder_noise, rate,
        controller_rate, ...). Returns rig_run.RigRun; raises RigError (one line)."""
        seconds, timeout = self._checked_run_args(seconds, answer_timeout)
        self._check_writers('before the run')
        self.recorder.reset()
        plant = self._make_plant(seconds, plant_params)
        self.plant = plant
        rate = float(plant.get_parameter('rate').value)
        D = int(round(rate / float(plant.get_parameter('controller_rate').value)))
        n_steps = int(round(seconds * rate))     # >= 1: the plant refuses a duration under a period
        watch = Watch(D, n_steps)
        self._watch_box[0] = watch
        self._stop.clear()
        done = self._done = Future()
        plant.finished.add_done_callback(lambda _f: done.done() or done.set_result(True))
        failure: list = []
        drained = threading.Event()
        thread = threading.Thread(target=self._spin, args=(plant, done, n_steps, D, failure, drained),
                                  name='flexcart_rig executor', daemon=True)
        t0 = time.monotonic()
        thread.start()
        try:
            error, wall_first, wall_last = self._watch(thread, plant, watch, timeout, rate, t0)
        finally:
            self._stop.set()
            thread.join(JOIN_TIMEOUT)
            if thread.is_alive():
                self._broken = True
        self._watch_box[0] = None
        error = error or self._run_failure(failure, drained)
        wall = (wall_last or time.monotonic()) - (wall_first if wall_first is not None else t0)
        resolution = float(plant.get_parameter('encoder_resolution').value)
        pubs = self.recorder.get_publishers_info_by_topic('encoder')
        if error is None:   # the check found one encoder publisher besides old plants': this plant
            self._old_plant_gids |= {bytes(i.endpoint_gid) for i in pubs}
        else:               # a failed run's plant may still be listed at the next run
            self._old_plant_gids |= {bytes(i.endpoint_gid) for i in pubs if i.node_name == plant.get_name()}
        if not self._broken:
            plant.destroy_node()
        self.plant = None
        if error is not None:
            self._failed_runs += 1
            raise error
        self.runs += 1
        settings = dict(plant_params, duration=seconds, domain_id=self.domain_id, executor=self.executor_kind)
        return assemble_run(states=self.recorder.states(), encoders=self.recorder.encoders(),
                            commands=self.recorder.commands, n_steps=n_steps, decimation=D, rate=rate,
                            encoder_resolution=resolution, wall_time=wall,
                            settings=settings, dropped=plant.dropped)

    def _checked_run_args(self, seconds, answer_timeout) -> tuple[float, float]:
        """(run length, answer timeout) of run(), checked; and the rig able to run."""
        if self._broken:
            raise RigError('the rig is unusable: a callback of an earlier run never returned')
        try:
            seconds = float(seconds)
        except (TypeError, ValueError):
            raise RigError(f'run length must be a number of seconds, got {seconds!r}') from None
        if not (math.isfinite(seconds) and seconds > 0):
            raise RigError(f'run length must be > 0 s, got {seconds!r}')
        timeout = self.answer_timeout if answer_timeout is None else float(answer_timeout)
        if not (math.isfinite(timeout) and timeout > 0):
            raise RigError(f'answer_timeout must be > 0 s, got {answer_timeout!r}')
        if not self.nodes:
            raise RigError('no controller node: create one with context=flexcart_rig.context and add it with '
                           'flexcart_rig.add_node(node) before run()')
        return seconds, timeout

    def _spin(self, plant, done, n_steps: int, D: int, failure: list, drained) -> None:
        """Every executor call of the run, in the executor thread. The executor is the rig's (made
        at the first run, kept for the next ones), and it is spun with a finite timeout: rclpy
        7.1.5's EventsExecutor.spin_until_future_complete(future) without one never runs a timer
        (here: the plant's start-up watchdog, so the plant never starts)."""
        executor = self.executor
        if executor is None:
            executor = self.executor = _make_executor(self.executor_kind, self.context)
        nodes = [n for n in [self.recorder] + self.nodes if n not in self._in_executor] + [plant]
        try:
            for node in nodes:
                executor.add_node(node)
                self._in_executor.append(node)
            while not done.done():
                executor.spin_until_future_complete(done, timeout_sec=1.0)
            if plant.finished.done():
                self._drain(executor, n_steps, D)
                drained.set()
        except BaseException as exc:          # a user's callback raised: the run fails with it
            failure.append(exc)
        finally:
            try:
                executor.remove_node(plant)
                self._in_executor.remove(plant)
            except Exception:
                pass

    def _watch(self, thread, plant, watch, timeout: float, rate: float, t0: float):
        """The watchdog, in the caller's thread, while the executor thread runs: (RigError or
        None, wall time of the first answered sample, wall time the plant finished)."""
        wall_first = wall_last = None
        refused_before = plant.implausible + plant.foreign
        while thread.is_alive():
            thread.join(POLL)
            now = time.monotonic()
            if wall_last is None and plant.finished.done():
                wall_last = now
            if wall_first is None and watch.first_seen is not None:
                wall_first = watch.first_seen
            if wall_first is None and plant.pending is None:    # the plant has not started
                if now - t0 > self.start_timeout:
                    return self._start_failure(), wall_first, wall_last
                continue
            if plant.implausible + plant.foreign > refused_before:
                kind, detail = plant.refusals.latest
                return RigError(f'the plant refused the answer to sample {plant.pending}: {kind} '
                                f'({detail})'), wall_first, wall_last
            k, last = watch.stalled(now, timeout), watch.last_answered
            blocked = now - self.recorder.last_take
            if blocked > timeout and plant.pending is not None:
                # A callback holds the executor: nothing reaches the watch, whose view is stale.
                k, last = plant.pending, (plant.command_sample if plant.command_sample >= 0 else None)
            if k is not None:
                return RigError(
                    f'the controller did not answer sample {k} (t = {k / rate:.4f} s) within '
                    f'{timeout:g} s wall: a MotorCommand with sample = {k} is what the plant waits for '
                    f'(last answered: {"none" if last is None else last})'
                    + (f'; a callback has held the executor for {blocked:.1f} s' if blocked > timeout else ''),
                    ), wall_first, wall_last
        return None, wall_first, wall_last

    def _run_failure(self, failure: list, drained) -> RigError | None:
        """Why a run that the watchdog did not stop failed, or None."""
        if failure:
            exc = failure[0]
            error = RigError(f'a callback raised during the run: {type(exc).__name__}: {exc}')
            error.__cause__ = exc
            return error
        if self._broken:
            return RigError('the executor did not stop: a callback never returned')
        if not drained.is_set():
            return RigError('the run stopped before the plant finished')
        try:
            self._check_writers('during the run')
        except RigError as exc:
            return exc
        return None

    def _on_stop_timer(self) -> None:
        # In the executor thread: the watchdog (main thread) asked the run to stop.
        done = self._done
        if done is not None and self._stop.is_set() and not done.done():
            done.set_result(False)

    def _start_failure(self) -> RigError:
        subs = self.recorder.count_subscribers('encoder')
        return RigError(f'the plant did not start within {self.start_timeout:g} s: encoder has {subs} subscriber(s), '
                        f'it waits for 2 (your controller and the rig\'s recorder): does your node subscribe '
                        'encoder (flexcart_msgs/EncoderCounts)?')

    def _drain(self, executor, n_steps, D) -> None:
        """Spin until the recorder has every sample and every tick's answer (or DRAIN_TIMEOUT)."""
        rec = self.recorder
        need_ticks = set(range(0, n_steps, D))
        end = time.monotonic() + DRAIN_TIMEOUT

        unsent = self.plant.dropped if self.plant is not None else 0   # drop_probability

        def complete():
            rec.take()
            if len(rec.truth) < n_steps + 1 or len(rec.encoder_raws) < n_steps + 1 - unsent:
                return False
            return rec.commands and max(s for s, _ in rec.commands) >= max(need_ticks, default=0)

        while not complete() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)

    # ------------------------------------------------------------------ teardown
    def close(self) -> None:
        """Destroy the rig's nodes and the user's, and shut the Context down."""
        if not self._broken:
            if self.executor is not None:
                for node in list(self._in_executor):
                    try:
                        self.executor.remove_node(node)
                    except Exception:
                        pass
                try:
                    self.executor.shutdown(timeout_sec=1.0)
                except Exception:
                    pass
            for node in [self.recorder, self.clock_reader] + self.nodes:
                try:
                    node.destroy_node()
                except Exception:
                    pass
        if self.context.ok():
            rclpy.shutdown(context=self.context)
