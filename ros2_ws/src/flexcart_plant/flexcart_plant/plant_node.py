"""The plant node: the simulated Quanser IP02 + LFJ rig on the wire.

A thin ROS shell around `flexcart_core.rig.Rig` (the same discrete model `flexcart simulate
--fidelity rig` runs): it translates MotorCommand messages into `Rig.step()` calls and the rig's
state into EncoderCounts (what the Q4 counters count) and PlantState (ground truth).

Topics (relative, so `--ros-args -r __ns:=/rig2` runs a second rig):
    encoder (flexcart_msgs/EncoderCounts)   published every plant step (1 kHz default)
    plant_state (flexcart_msgs/PlantState)  published every plant step (while it has a reader)
    /clock (rosgraph_msgs/Clock)            lockstep only: the plant owns time; once per controller
                                            tick (every D-th sample) and at the last sample
    motor_command (flexcart_msgs/MotorCommand)  subscribed

Modes:
    realtime  sample k is due at start + k / rate on the steady clock; a timer steps the due
              samples with the latest command (then, alone in its executor, the node sleeps until
              each next sample in a wait on motor_command for a 20 ms slice); a command older
              than `command_timeout` (s) drives the amplifier to 0 V, as the real rig does.
    lockstep  sample k = state after k plant steps. At each controller tick (k % D == 0,
              D = rate / controller_rate) the plant publishes sample k and waits for the
              MotorCommand with .sample == k, then applies it for the next D steps (publishing
              every new sample). Nothing depends on wall time while the controller answers, so a
              run is deterministic. The pending sample is re-published every `republish_period`
              wall seconds while unanswered (messages can be lost during discovery). If no answer
              comes for `lockstep_timeout` wall seconds (60 s for sample 0, discovery) the
              controller is taken as lost: the
              plant applies 0 V for that tick (PlantState.command_timed_out) and from then on waits
              only `command_timeout` wall seconds per tick until the controller answers again.

Faults (read-only parameters, default off): `encoder_noise` (counts, std dev), `drop_probability`
(an encoder sample is not published) and `encoder_delay_samples` = d: the EncoderCounts message of
sample k carries the counts of sample k - d (the counts at start-up, sample 0, while k < d), a
transport/processing delay of d plant periods such as the real Q4 read-out path could have. The
message keeps the sample index and stamp of sample k (the lockstep handshake is unchanged, so a
delayed run stays deterministic); PlantState is ground truth and is never delayed.
"""
from __future__ import annotations

import collections
import math
import os
import sys
import time
import uuid

import numpy as np
import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock as RclpyClock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future

from flexcart_msgs.msg import EncoderCounts, MotorCommand, PlantProgress, PlantState
from rosgraph_msgs.msg import Clock

from flexcart_runtime.diagnostics import DeadlineDiagnostics
from flexcart_runtime.data_qos import LOCKSTEP_BLOCKING_S, data_qos
from flexcart_runtime.direct_wait import DirectWait, alone_in_executor
from flexcart_runtime.node_main import run_node
from flexcart_runtime.node_params import NodeConfigError
from flexcart_runtime import wire
from .command_checks import answers_no_published_sample, implausible_command
from .parameters import declare_plant_parameters
from flexcart_core.params import ParamsError
from flexcart_runtime.ratelog import RateLimitedLog, shown
from flexcart_core.rig import Rig

# Realtime: reliable keep-last DATA_DEPTH; lockstep: keep-all (flexcart_runtime.data_qos).
DATA_DEPTH = 1000
COMMAND_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
# The latest progress of the run, also for a reader that comes late (the launcher's watcher).
PROGRESS_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# s wall the realtime plant waits at the end, over all its publishers, for subscribers to
# acknowledge every sample (lockstep: LOCKSTEP_BLOCKING_S). Fast DDS acknowledges on its heartbeat
# period (20 ms in the project's profile), so this is a bound, not the usual wait (2 s: what 0.5 s
# per publisher allowed before); completeness of the bag is checked by `flexcart analyze`.
ACK_TIMEOUT = 2.0
MAX_CATCH_UP = 50       # realtime: most plant steps made up in one timer callback
STARTUP_TIMEOUT = 60.0   # s wall the plant waits for the answer to sample 0 in lockstep
PROGRESS_PERIOD = 0.5    # s wall between PlantProgress messages (parameter progress)
DIRECT_SLICE = 0.02      # s wall of lockstep hand-offs outside the executor per command callback

class PlantNode(Node):
    """The rig. Raises NodeConfigError (one line, naming the parameter) on bad parameters.

    sample_observer: None, or a callable given each sample's ground truth as the sample is
    published, (sample, stamp_ns, Rig.state_values(), command_timed_out), in the thread that
    steps the rig: for a program that holds the node itself (the pytest rig) and so reads the
    run from the plant instead of subscribing plant_state. It counts as one plant_state reader
    for `wait_subscribers`. PlantState is packed and published only while a reader is matched
    (the topic is volatile: a reader gets the samples from its match on, with or without this).
    """

    def __init__(self, *, sample_observer=None, **kwargs):
        super().__init__('flexcart_plant', **kwargs)
        self.sample_observer = sample_observer
        try:
            declare_plant_parameters(self)
        except rclpy.exceptions.ParameterException as exc:
            raise NodeConfigError(str(exc)) from None
        except ParamsError as exc:
            raise NodeConfigError(str(exc)) from None

        # The topics first, then the rig: with the endpoints already announced, the rig's set-up
        # (its exact step, flexcart_core.rig.zoh_discretize) overlaps their discovery by the
        # recorder and the controller.
        self._create_endpoints()

        p = self.rig_params
        self.dt = 1.0 / self.rate
        initial = self.initial_positions if self.initial_positions else self.initial_position
        self.rig = Rig(p, dt=self.dt, initial_position=initial, encoder_noise=self.encoder_noise,
                       rng_seed=self.rng_seed)
        self.drop_rng = np.random.default_rng(self.rng_seed + 7919)
        # One step of a throwaway rig: what numpy and its BLAS allocate on first use is allocated
        # now, before the memory is locked, not at sample 1 (measured there: 0.8 ms, and 9 ms when
        # locked memory was faulted in whole).
        Rig(p, dt=self.dt, initial_position=initial).step(1.0)
        self.n_steps_total = int(round(self.duration * self.rate)) if self.duration > 0 else 0

        # The sample's messages are published as their serialized images (wire.py: one struct
        # pack each, no message objects to fill and convert); the encoder's in _init_run_state.
        self._state_wire = wire.PlantStateWire(p.n_carts)

        self._init_run_state()
        self._step_ns = None               # realtime: system time of the sample being stepped
        self.started = False
        self.finished: Future = Future()
        self._progress_wall = 0.0
        self.wall_start = None

        # Lockstep handshake state.
        self.pending = None                # sample index awaiting its command
        self.pending_since = 0.0           # wall time it was (re)published first
        self.pending_republished = 0.0
        self.controller_lost = False
        self.republished = 0
        self.final_pending = False         # the pending sample is the run's last (lockstep)

        if self.mode == 'realtime':
            # Steady clock: the samples follow time.monotonic() (see _on_realtime_tick), and so
            # does the controller's timer, so a system clock step moves neither.
            self.timer = self.create_timer(self.dt, self._on_realtime_tick,
                                           clock=RclpyClock(clock_type=ClockType.STEADY_TIME))
        else:
            self.timer = self.create_timer(min(self.republish_period, 0.01), self._on_lockstep_watchdog)
        # Deadline misses on `diagnostics` every second (and the totals at the end): a bag shows them.
        self.diagnostics = DeadlineDiagnostics(self, self.deadline_misses, self._diagnostics_stamp_ns)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f'plant up: {p.n_carts} carts, mode {self.mode}, {self.rate:g} Hz'
            + (f', controller {self.controller_rate:g} Hz (D = {self.decimation})' if self.mode == 'lockstep' else '')
            + (f', duration {self.duration:g} s' if self.duration > 0 else ''))

    def _create_endpoints(self) -> None:
        qos = data_qos(self.mode, DATA_DEPTH)
        self.pub_encoder = self.create_publisher(EncoderCounts, 'encoder', qos)
        self.pub_state = self.create_publisher(PlantState, 'plant_state', qos)
        self.pub_clock = (self.create_publisher(Clock, '/clock', qos)
                          if self.mode == 'lockstep' else None)
        self.pub_progress = (self.create_publisher(PlantProgress, 'plant_progress', PROGRESS_QOS)
                             if self.progress else None)
        # Taken as the bytes that arrived and read by wire.read_motor_command (cheaper than rclpy's
        # conversion to a message object, and on the loop's critical path in lockstep).
        self.sub_command = self.create_subscription(MotorCommand, 'motor_command', self._on_command,
                                                    COMMAND_QOS, raw=True)
        self.direct_command = DirectWait(self, self.sub_command)

    def _init_run_state(self) -> None:
        """The command held, the safety and deadline counters, the run's bookkeeping."""
        # Command state.
        self.command = 0.0                 # last accepted command (V), before D/A
        self.command_stamp_ns = None       # its header stamp (ns): its age is judged by it
        self.command_sample = -1           # its MotorCommand.sample
        self.timed_out = True              # amplifier held at 0 V (no command yet)
        # Safety (see _check_command): refused commands, by reason, logged rate-limited.
        self.refusals = RateLimitedLog(self.get_logger())
        self.foreign = 0                   # refused: another source owns the motor
        self.implausible = 0               # refused: NaN/inf, beyond the D/A range, bad stamp
        self.owner = None                  # the source (MotorCommand.header.frame_id) owning the motor
        self.owner_heard = 0.0             # time.monotonic() of the owner's last accepted command
        self.start_ns = time.time_ns()     # realtime: commands stamped before this are refused
        # Source token in EncoderCounts.header.frame_id: a controller follows one plant.
        self.source_id = f'{self.get_fully_qualified_name()}#{os.getpid()}-{uuid.uuid4().hex[:8]}'
        self._encoder_wire = wire.EncoderCountsWire(self.rig_params.n_carts, self.source_id)
        self._applied_stamp_ns = None      # command applied over the last step (PlantState)
        self._applied_sample = -1
        self.dropped = 0                   # encoder samples not published (drop_probability)
        self.overruns = 0                  # realtime samples skipped after a stall (> MAX_CATCH_UP late)
        self.late_samples = 0              # realtime samples stepped more than one period after due
        self.timed_out_samples = 0         # samples at 0 V because the command was too old / missing
        self.last_published_counts = None  # what the controller saw last (lockstep drop = hold)
        # Counts of the last d + 1 samples (one entry per sample): [0] is sample k - d.
        self.counts_history = collections.deque(maxlen=self.encoder_delay_samples + 1)


    def destroy_node(self):
        self.direct_command.destroy()
        super().destroy_node()

    def deadline_misses(self) -> dict:
        """The plant's missed deadlines so far (cumulative): samples stepped late, samples skipped
        after a stall, samples run at 0 V for want of a fresh command."""
        return {'late_samples': self.late_samples, 'skipped_samples': self.overruns,
                'timed_out_samples': self.timed_out_samples}

    def _diagnostics_stamp_ns(self) -> int | None:
        # The node's time: the sim time of the latest sample in lockstep (none before sample 0),
        # the system clock in realtime.
        if self.mode == 'lockstep':
            if not self.started:
                return None
            return int(round(self.rig.sample * 1e9 / self.rate))
        return time.time_ns()

    # ---------------------------------------------------------------- parameters
    def _on_set_parameters(self, params) -> SetParametersResult:
        # Every plant parameter is fixed once the rig runs (declared read_only); refuse with a reason.
        return SetParametersResult(successful=False,
                                   reason='plant parameters are fixed at start-up; restart the plant')

    # ---------------------------------------------------------------- commands
    def _on_command(self, data: bytes) -> None:
        self._handle_command(data)
        if self.mode != 'lockstep' or not alone_in_executor(self):
            return
        # Lockstep fast path: wait for the next answers right here, for one slice of wall time,
        # instead of one executor round per tick (see direct_wait.py). The watchdog and the
        # parameter services run again when the slice ends or an answer is late.
        end = time.monotonic() + DIRECT_SLICE
        while self.pending is not None and not self.finished.done() and self.context.ok():
            left = end - time.monotonic()
            if left <= 0:
                break
            nxt = self.direct_command.take(left)
            if nxt is None:
                break
            self._handle_command(nxt)

    @property
    def rejected(self) -> int:
        """MotorCommands refused so far, for any reason."""
        return self.foreign + self.implausible

    def _check_command(self, msg: wire.CommandSample) -> bool:
        """True when the command may drive the motor: plausible, and from the source owning it.

        Ownership: the first source heard (MotorCommand.header.frame_id, which the PD controller
        sets to a token unique to its process) owns the motor; commands from any other source
        are refused and counted (PlantState.foreign_commands). Hand-over: once the owner has sent
        nothing for `owner_timeout` s (it died, or stopped), the next source heard owns it; by
        then the amplifier is already at 0 V (command_timeout <= owner_timeout).
        """
        bad = implausible_command(msg, self.rig_params.command_range,
                                  (self.start_ns, self.command_timeout) if self.mode == 'realtime' else None)
        source, now = msg.frame_id, time.monotonic()
        takes_over = source != self.owner and (self.owner is None or now - self.owner_heard > self.owner_timeout)
        if bad is None and source != self.owner and not takes_over:
            self.foreign += 1
            self.refusals.refuse('MotorCommand from a source that does not own the motor',
                                 f'source {shown(source)}, {msg.voltage:g} V (owner {shown(self.owner)})')
            return False
        bad = bad or answers_no_published_sample(msg, self.rig.sample)
        if bad is not None:
            self.implausible += 1
            self.refusals.refuse(*bad)
            return False
        if takes_over:
            if self.owner is None:
                self.get_logger().info(f'motor owned by command source {shown(source)}')
            else:
                self.get_logger().warning(f'motor handed over from command source {shown(self.owner)} (silent '
                                          f'for {now - self.owner_heard:.3f} s) to {shown(source)}')
            self.owner = source
        self.owner_heard = now
        return True

    def _handle_command(self, data: bytes) -> None:
        try:
            msg = wire.read_motor_command(data, MotorCommand)
        except ValueError as exc:
            self.implausible += 1
            self.refusals.refuse('MotorCommand that cannot be read', str(exc))
            return
        if not self._check_command(msg):
            return
        v = msg.voltage
        stamp_ns = msg.stamp_ns
        if self.mode == 'realtime':
            # The newest command wins, by its stamp: a backlog read late (the plant ran behind)
            # is skipped, not worked through oldest first.
            if self.command_stamp_ns is None or stamp_ns >= self.command_stamp_ns:
                self.command = v
                self.command_stamp_ns = stamp_ns
                self.command_sample = int(msg.sample)
            return
        if self.pending is None or msg.sample != self.pending:
            return  # a duplicate answer, or one for a sample already done
        self.command = v
        self.command_stamp_ns = stamp_ns
        self.command_sample = int(msg.sample)
        self.timed_out = False
        if msg.sample == 0:
            self._publish_progress()   # the run proper starts: the loop is closed
        if self.controller_lost:
            self.get_logger().info(f'controller answers again at sample {msg.sample}')
            self.controller_lost = False
        self._advance_lockstep()

    # ---------------------------------------------------------------- publishing
    def _ready(self) -> bool:
        w = self.wait_subscribers
        if w <= 0:
            return True
        return (self.pub_encoder.get_subscription_count() >= w
                and self.pub_state.get_subscription_count() + (self.sample_observer is not None) >= w - 1
                and (self.pub_clock is None or self.pub_clock.get_subscription_count() >= self.wait_clock_subscribers)
                and (self.pub_progress is None or self.pub_progress.get_subscription_count() > 0))  # the launcher's watch

    def _earlier_sample(self):
        """A sample inside a controller tick: its EncoderCounts, serialized (or None), and what
        its PlantState is packed from once the tick's encoder message is out (_publish_batch_end)."""
        stamp_ns = self._sample_stamp_ns()
        enc = self._encoder_message(stamp_ns, controller_tick=False)
        return enc, (self.rig.sample, stamp_ns, self.rig.state_values())

    def _sample_stamp_ns(self) -> int:
        if self.mode == 'lockstep':
            # Sim time of sample k is exactly k / rate (integer nanoseconds): deterministic stamps.
            return int(round(self.rig.sample * 1e9 / self.rate))
        # System time (use_sim_time is refused in realtime): what command stamps are judged by.
        return self._step_ns if self._step_ns is not None else time.time_ns()

    def _state_message(self, stamp_ns: int, sample: int, s) -> bytes:
        """PlantState (ground truth) of `sample` with its Rig.state_values() `s`, serialized (every
        field set); of this controller tick's samples (the command, its stamp and the counters are
        the same for every sample of a tick)."""
        if self._applied_stamp_ns is None or sample == 0:
            command_sample, command_age = -1, math.nan
        else:
            command_sample = int(self._applied_sample)
            command_age = (stamp_ns - self._applied_stamp_ns) * 1e-9
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        return self._state_wire.pack(
            sec, nanosec, sample, s.position, s.velocity, s.current, s.voltage, s.power,
            s.commanded_voltage, s.at_end_stop,
            bool(self.timed_out), int(self.rejected), int(self.foreign), int(self.implausible),
            command_sample, command_age)

    def _encoder_message(self, stamp_ns: int, *, controller_tick: bool) -> bytes | None:
        """EncoderCounts of the current sample, serialized; None when it is dropped
        (drop_probability); in lockstep a dropped controller-tick sample is still sent, as the
        handshake, with the counts the controller holds after a lost sample (the last it got)."""
        self.counts_history.append(self.rig.counts)
        counts = self.counts_history[0]    # sample k - d (sample 0 while k < d)
        drop = self.drop_probability > 0 and self.drop_rng.random() < self.drop_probability
        if drop:
            self.dropped += 1
            if self.mode == 'realtime' or not controller_tick:
                return None
            if self.last_published_counts is not None:
                counts = self.last_published_counts
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        enc = self._encoder_wire.pack(sec, nanosec, int(self.rig.sample), counts)
        self.last_published_counts = counts
        self._last_encoder_msg = enc
        return enc

    def _publish_states(self, samples, stamp_ns: int) -> None:
        """/clock at `stamp_ns` (lockstep), then the ground truth of each (sample, stamp_ns,
        state values): counted, given to the sample observer, and published as PlantState while
        plant_state has a reader (with none, not packed either)."""
        if self.pub_clock is not None:
            self.pub_clock.publish(wire.clock(*divmod(stamp_ns, 1_000_000_000)))
        observer = self.sample_observer
        published = self.pub_state.get_subscription_count() > 0
        for sample, t, values in samples:
            if self.timed_out and self.command_stamp_ns is not None and sample > 0:
                self.timed_out_samples += 1    # (not before the first command: nothing was late yet)
            if observer is not None:
                observer(sample, t, values, bool(self.timed_out))
            if published:
                self.pub_state.publish(self._state_message(t, sample, values))

    def _publish_sample(self, *, controller_tick: bool) -> None:
        self._publish_batch_end([], controller_tick=controller_tick)

    def _publish_progress(self, finished: bool = False) -> None:
        if self.pub_progress is None:
            return
        self._progress_wall = time.monotonic()
        self.pub_progress.publish(PlantProgress(sample=int(self.rig.sample), time=float(self.rig.time),
                                                finished=finished))

    def _report_progress(self) -> None:
        # None while the last sample waits for its answer: the final report (_finish) says the run
        # is over, and one at the full duration before it would say so too early.
        if self.final_pending:
            return
        if self.pub_progress is not None and time.monotonic() - self._progress_wall >= PROGRESS_PERIOD:
            self._publish_progress()

    def _finish(self) -> None:
        self._publish_progress(finished=True)
        self.diagnostics.finish()
        # Make sure subscribers (the recorder, the launcher) have every sample before this process
        # goes away; in lockstep a reader that is behind gets as long as publish() would wait for
        # it. One bound for all publishers: a dead reader (SIGKILLed, still matched) costs it once.
        end = time.monotonic() + (LOCKSTEP_BLOCKING_S if self.mode == 'lockstep' else ACK_TIMEOUT)
        for pub in (self.pub_encoder, self.pub_state, self.pub_clock, self.pub_progress):
            if pub is not None:
                pub.wait_for_all_acked(Duration(nanoseconds=int(1e9 * max(0.0, end - time.monotonic()))))
        self.get_logger().info(f'plant done: {self.rig.sample} samples ({self.rig.time:.3f} s), '
                               f'{self.rejected} commands rejected ({self.foreign} from another source, {self.implausible} '
                               f'implausible), {self.dropped} encoder samples dropped'
                               + (f', {self.overruns} realtime samples skipped after stalls' if self.overruns else ''))
        if not self.finished.done():
            self.finished.set_result(0)

    def _start(self, now: float) -> bool:
        """Publish sample 0 once every expected reader is matched; True when it did."""
        if not self._ready():
            return False
        self.started = True
        self.wall_start = now
        self._publish_sample(controller_tick=True)
        return True

    # ---------------------------------------------------------------- lockstep
    def _on_lockstep_watchdog(self) -> None:
        if self.finished.done():
            return
        now = time.monotonic()
        if not self.started:
            if self._start(now):
                self._await(0, now)
            return
        self._report_progress()
        waited = now - self.pending_since
        if self.controller_lost:
            limit = self.command_timeout
        elif self.pending == 0:
            # The first answer may wait for the controller's discovery of this plant (seconds on a
            # loaded machine); a run that falls back to 0 V here would not be deterministic.
            limit = max(self.lockstep_timeout, STARTUP_TIMEOUT)
        else:
            limit = self.lockstep_timeout
        if waited >= limit:
            if not self.controller_lost:
                self.get_logger().warning(
                    f'no command for sample {self.pending} within {limit:g} s (wall): controller lost, '
                    'applying 0 V')
                self.controller_lost = True
            self.command = 0.0
            self.timed_out = True
            self._advance_lockstep()
        elif now - self.pending_republished >= self.republish_period:
            self.pub_encoder.publish(self._last_encoder_msg)
            self.pending_republished = now
            self.republished += 1
            self.get_logger().info(f'no answer to sample {self.pending} after {waited:.3f} s (wall): '
                                   're-published it')

    def _await(self, sample: int, now: float) -> None:
        self.pending = sample
        self.pending_since = now
        self.pending_republished = now

    def _advance_lockstep(self) -> None:
        """Apply the held command for D steps, then publish the D new samples."""
        u = 0.0 if self.timed_out else self.command
        if self.timed_out:
            self._applied_stamp_ns, self._applied_sample = None, -1
        else:
            self._applied_stamp_ns, self._applied_sample = self.command_stamp_ns, self.command_sample
        if self.final_pending:
            # The answer to the last sample (or its timeout): the loop's last exchange is done.
            self.pending = None
            self._finish()
            return
        batch = []
        for j in range(self.decimation):
            self.rig.step(u)
            last = self.n_steps_total and self.rig.sample >= self.n_steps_total
            tick = j == self.decimation - 1
            if last or tick:
                self._publish_batch_end(batch, controller_tick=tick)
            else:
                batch.append(self._earlier_sample())
            if last:
                if tick:
                    # A last sample on a controller tick is answered like every other (the bag
                    # holds that answer, the offline loop computes it): the run ends with it, not
                    # at the publish (the launcher then stopped the controller before it answered).
                    self.final_pending = True
                    self._await(self.rig.sample, time.monotonic())
                    return
                self.pending = None
                self._finish()
                return
        self._await(self.rig.sample, time.monotonic())
        self._report_progress()

    def _publish_batch_end(self, batch, *, controller_tick: bool) -> None:
        """Publish a batch of samples (one controller tick; `batch`: its earlier samples, from
        _earlier_sample; the current sample is its last), the controller's critical path first:
        the encoder message it answers is built and sent before anything else, so the controller
        computes while the plant packs the tick's PlantStates and publishes the rest. (Every message
        has its sample index and stamp: the order carries nothing.) /clock once per batch, at its
        last sample: sim time in steps of the controller period, all a reader of /clock can act
        on (the plant is stepped by the handshake), half the messages of one per sample."""
        stamp_ns = self._sample_stamp_ns()
        enc = self._encoder_message(stamp_ns, controller_tick=controller_tick)
        if enc is not None:
            self.pub_encoder.publish(enc)
        for earlier, _ in batch[::-1]:
            if earlier is not None:
                self.pub_encoder.publish(earlier)
        self._publish_states([k_t_v for _, k_t_v in batch] + [(self.rig.sample, stamp_ns, self.rig.state_values())],
                             stamp_ns)

    # ---------------------------------------------------------------- realtime
    def _on_realtime_tick(self) -> None:
        if self.finished.done():
            return
        now = time.monotonic()
        if not self.started:
            if not self._start(now):
                return
            self._publish_progress()   # and on into the fast path: sample 1 is due in 1 ms
        self._step_due(now)
        if self.finished.done() or not alone_in_executor(self):
            return
        # Realtime fast path: for one slice of wall time, sleep until each sample is due in a wait
        # on motor_command (commands taken the moment they arrive), not one executor round per
        # sample: samples on time, executor overhead once per slice; parameters after the slice.
        end = now + DIRECT_SLICE
        while not self.finished.done() and self.context.ok():
            due_at = self.wall_start + (self.rig.sample + 1) / self.rate
            if due_at > end:
                break
            self.direct_command.take_until(due_at, self._handle_command)
            self._step_due(time.monotonic())
        self._report_progress()

    def _drain_commands(self) -> None:
        """Take every command already queued (the newest by stamp wins, _handle_command), so a
        plant that ran behind applies the latest command, not the oldest of a backlog."""
        for _ in range(10 * COMMAND_QOS.depth):
            data = self.direct_command.take(0.0)
            if data is None:
                return
            self._handle_command(data)

    def _step_due(self, now: float) -> None:
        # The rig's time follows the wall clock: a late timer (rclpy skips late periods) is made
        # up by stepping the samples that are due, so the plant runs at `rate` on average. More
        # than MAX_CATCH_UP behind (the process was stalled) the backlog is dropped and counted.
        due = int((now - self.wall_start) * self.rate) - self.rig.sample
        if due > MAX_CATCH_UP:
            self.overruns += due - 1
            self.wall_start += (due - 1) / self.rate
            due = 1
        for _ in range(max(due, 0)):
            # Late: stepped more than one period after the sample was due.
            if now - (self.wall_start + (self.rig.sample + 1) / self.rate) > self.dt:
                self.late_samples += 1
            # Before every step, not once per batch: commands that arrive while the plant catches
            # up on late samples are applied at the next sample.
            self._drain_commands()
            # Age by the command's stamp at this sample (not by when it was read).
            self._step_ns = step_ns = time.time_ns()
            fresh = (self.command_stamp_ns is not None
                     and step_ns - self.command_stamp_ns <= self.command_timeout * 1e9)
            if not fresh and not self.timed_out:
                self.get_logger().warning(f'no command for {self.command_timeout:g} s: amplifier to 0 V')
            elif fresh and self.timed_out and self.command_stamp_ns is not None:
                self.get_logger().info('commands arriving: amplifier follows the controller')
            self.timed_out = not fresh
            if fresh:
                self._applied_stamp_ns, self._applied_sample = self.command_stamp_ns, self.command_sample
            else:
                self._applied_stamp_ns, self._applied_sample = None, -1
            self.rig.step(self.command if fresh else 0.0)
            self._publish_sample(controller_tick=True)
            self._step_ns = None
            if self.n_steps_total and self.rig.sample >= self.n_steps_total:
                self._finish()
                return
        self._report_progress()


def main(args=None) -> int:
    return run_node(PlantNode, 'plant_node', args)


if __name__ == '__main__':
    sys.exit(main())
