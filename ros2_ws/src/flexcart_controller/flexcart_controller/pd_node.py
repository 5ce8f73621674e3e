"""The PD controller node: non-collocated PD on the last (passive) cart's encoder.

A thin ROS shell around `flexcart_core.pd.DiscretePD` (ramp-invariant discretization of
the filtered PD, saturated at +-voltage_limit): EncoderCounts in, MotorCommand out.

Topics (relative): subscribes `encoder` (flexcart_msgs/EncoderCounts), publishes
`motor_command` (flexcart_msgs/MotorCommand).

Modes:
    realtime  ticks on a grid at `rate` on the steady clock (an rclpy timer runs the due tick;
              a late one is skipped, never bunched) compute u from the latest encoder sample;
              the grid's phase is kept half a plant period after the plant's samples
              (_track_phase). No sample for `encoder_timeout` (s) -> 0 V, logged once (and again
              when samples come back). No command before `motor_command` first has
              `wait_subscribers` readers by this writer's count (a late recorder would miss the kick).
    lockstep  every encoder sample k with k % D == 0 (D = plant_rate / rate) is answered with
              MotorCommand.sample = k, computed from that sample's counts: exactly the offline loop
              `if k % D == 0: u = pd.update(r, counts[-1] * resolution)`. A duplicate of a sample
              already answered is answered again with the same voltage (no second PD update), so
              the plant may re-publish a pending sample safely.
Run-time changes (validated, the old value kept on refusal): kp, kd, setpoint.
Alone in its executor the node waits for samples outside the executor for 20 ms slices
(flexcart_runtime.direct_wait); a parameter change then takes effect within one slice.
"""
from __future__ import annotations

import math
import os
import sys
import time
import uuid

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from flexcart_msgs.msg import EncoderCounts, MotorCommand

from flexcart_runtime.data_qos import LOCKSTEP_BLOCKING_S, data_qos
from flexcart_runtime.diagnostics import DeadlineDiagnostics
from flexcart_runtime.direct_wait import DirectWait, alone_in_executor
from flexcart_runtime.node_main import run_node
from flexcart_runtime.node_params import (NodeConfigError, accept_integers_for_doubles, declare_checked,
                                          declare_realtime_parameters, refuse_unknown_parameters)
from flexcart_runtime.ratelog import RateLimitedLog, shown
from flexcart_runtime.wire import EncoderSample, MotorCommandWire, read_encoder_counts

from flexcart_core.params import load_params
from flexcart_core.pd import (DERIVATIVE_ON, KD_RANGE, KP_RANGE, PD_FORMS, DiscretePD, SetpointShaper,
                              controller_divisor)
from flexcart_core.quantizers import position_from_counts

ENCODER_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
COMMAND_DEPTH = 1000       # realtime keep-last; lockstep keep-all (flexcart_runtime.data_qos)
MODES = ('lockstep', 'realtime')
RUNTIME_PARAMETERS = ('kp', 'kd', 'setpoint')
# Declared ranges (also the run-time validation).
SETPOINT_RANGE = (-0.5, 0.5)     # m (the travel is 0.814 m)
PHASE_TARGET = 0.5               # realtime: tick phase on the sample grid (plant periods after a sample)
PHASE_WINDOW = 250               # realtime: ticks per phase check (0.5 s at 500 Hz)
PHASE_TOLERANCE = 0.2            # realtime: phase error (plant periods) that moves the tick grid
DIRECT_SLICE = 0.02              # s wall of lockstep samples taken outside the executor per callback
ACK_TIMEOUT = 2.0                # s at most the node waits at its end for its commands to be acknowledged
SETPOINT_MARGIN = 0.02           # m kept free before the end stops: |setpoint| <= travel / 2 - this
JUMP_MARGIN = 50                 # counts allowed beyond max_speed between two samples (noise, quantization)
DOUBLE_PARAMETERS = ('kp', 'kd', 'tau', 'setpoint', 'rate', 'voltage_limit', 'encoder_timeout',
                     'encoder_resolution', 'travel', 'plant_rate', 'rate_limit', 'prefilter_tau', 'max_speed',
                     'max_sample_age')


class PDControllerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('flexcart_pd_controller', **kwargs)
        accept_integers_for_doubles(self, DOUBLE_PARAMETERS)
        try:
            self._declare_all()
        except rclpy.exceptions.ParameterException as exc:
            raise NodeConfigError(str(exc)) from None
        try:
            self.pd = DiscretePD(self.kp, self.kd, tau=self.tau, dt=1.0 / self.rate, form=self.pd_form,
                                 voltage_limit=self.voltage_limit, derivative_on=self.derivative_on)
        except ValueError as exc:
            raise NodeConfigError(str(exc)) from None
        # Reference shaping (0 = off): the setpoint the PD sees, updated once per controller tick.
        self.shaper = SetpointShaper(rate_limit=self.rate_limit or None, prefilter_tau=self.prefilter_tau or None,
                                     dt=1.0 / self.rate)

        self.pub = self.create_publisher(MotorCommand, 'motor_command', data_qos(self.mode, COMMAND_DEPTH))
        # Samples are taken as the bytes that arrived and read by wire.read_encoder_counts, and
        # commands sent as wire images (cheaper than rclpy's conversions of message objects, and
        # on the loop's critical path in lockstep).
        self.sub = self.create_subscription(EncoderCounts, 'encoder', self._on_encoder, ENCODER_QOS, raw=True)
        self.direct_encoder = DirectWait(self, self.sub)
        self.wall = Clock(clock_type=ClockType.STEADY_TIME)

        self.latest_counts = None          # counts of the latest encoder sample (realtime)
        self.latest_sample = 0
        self.latest_wall = None            # time.monotonic() of its arrival
        self.latest_stamp_ns = 0           # its header stamp (ns)
        self.encoder_lost = False          # commanding 0 V for lack of samples (logged once)
        self.phase_sum, self.phase_count = [0.0, 0.0], 0   # realtime: tick phase on the sample grid
        self.phase_moves = 0               # times the tick grid was moved (_track_phase)
        self.tick_t0 = None                # realtime: time.monotonic() of tick 0
        self.ticks = 0                     # realtime: index of the next tick
        self.skipped_ticks = 0             # realtime: ticks not run because the node was late
        self.late_ticks = 0                # realtime: ticks run more than half a period after due
        self.timed_out_ticks = 0           # realtime: ticks at 0 V, no sample for encoder_timeout
        self.refusals = RateLimitedLog(self.get_logger())
        self.rejected = 0                  # EncoderCounts refused (wrong number of carts, implausible)
        self.implausible = 0               # of which implausible (jump, beyond the travel, bad stamp)
        self.stale_ticks = 0               # realtime ticks skipped: newest sample older than one period
        self.restarts = 0                  # realtime PD restarts after a gap > encoder_timeout
        self.start_ns = time.time_ns()     # realtime: samples stamped before this are refused
        self.last_accepted = None          # (sample, counts) of the last accepted sample (jump check)
        self.plant_source = None           # EncoderCounts.header.frame_id of the plant followed
        self.plant_heard = 0.0             # time.monotonic() of its last accepted sample
        self.foreign = 0                   # samples refused: from another plant (source)
        self.used_stamp_ns = None          # realtime: stamp of the sample the last PD update used
        self.used_y = 0.0                  # its measurement (m)
        self.max_sample_age_s = self.max_sample_age if self.max_sample_age > 0 else 1.0 / self.rate
        # Source token in MotorCommand.header.frame_id: the plant gives the motor to one source.
        self.source_id = f'{self.get_fully_qualified_name()}#{os.getpid()}-{uuid.uuid4().hex[:8]}'
        self.command_wire = MotorCommandWire(self.source_id)
        self.answered_sample = None        # lockstep: last sample answered, and its command
        self.answered_voltage = 0.0
        self.answered_stamp_ns = 0         # ... and its stamp (sim time)
        self.deferred = []                 # lockstep: commands waiting for subscribers
        # motor_command has had its wait_subscribers readers (_motor_command_readers_matched)
        self.readers_matched = self.wait_subscribers <= 0
        self.waiting_logged = False        # realtime: "no command until ..." said once
        self.commands_sent = 0

        if self.mode == 'realtime':
            self.timer = self.create_timer(1.0 / self.rate, self._on_timer, clock=self.wall)
        elif not self.readers_matched:    # lockstep: until motor_command has its readers
            self.timer = self.create_timer(0.005, self._flush_deferred, clock=self.wall)
        # Deadline misses on `diagnostics` every second (and the totals at the end): a bag shows them.
        self.diagnostics = DeadlineDiagnostics(self, self.deadline_misses, self._diagnostics_stamp_ns,
                                               refusals=lambda: {'refused_samples': self.rejected,
                                                                 'implausible_samples': self.implausible,
                                                                 'samples_from_another_plant': self.foreign})
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f'PD up: kp {self.kp:g} V/m, kd {self.kd:g} V*s/m, tau {self.tau:g} s, {self.pd_form}, '
            f'setpoint {self.setpoint:g} m, {self.rate:g} Hz, mode {self.mode}'
            + (f' (D = {self.decimation})' if self.mode == 'lockstep' else ''))

    def destroy_node(self):
        # Every command published reaches its reliable readers (the plant, a recorder) before the
        # writer goes, as the plant does for its samples (_finish): a reader that is behind (a
        # recorder starved on a loaded machine; a datagram lost) gets the rest only through this
        # writer's repairs, and a writer deleted first loses them for good (issue 17: the last
        # 109 commands of a lockstep run missing from its bag, although all 1501 were sent).
        if self.context.ok():       # (a context shut down first has no writer left to wait for)
            self.diagnostics.finish()
            self.pub.wait_for_all_acked(Duration(seconds=LOCKSTEP_BLOCKING_S if self.mode == 'lockstep'
                                                else ACK_TIMEOUT))
        self.direct_encoder.destroy()
        super().destroy_node()

    def deadline_misses(self) -> dict:
        """The controller's missed deadlines so far (cumulative, realtime): ticks skipped because
        the node was late, ticks run late, ticks without a fresh sample (no command sent), ticks
        at 0 V for want of samples."""
        return {'skipped_ticks': self.skipped_ticks, 'late_ticks': self.late_ticks,
                'stale_sample_ticks': self.stale_ticks, 'timed_out_ticks': self.timed_out_ticks}

    def _diagnostics_stamp_ns(self) -> int | None:
        # The system clock in realtime; in lockstep the stamp of the last sample answered (sim
        # time). Not the node's ROS clock: /clock reaches it between fast-path slices, up to 20 ms
        # behind the samples, and a report stamped that far back is written out of stamp order.
        if self.mode == 'realtime':
            return time.time_ns()
        return None if self.answered_sample is None else self.answered_stamp_ns

    # ---------------------------------------------------------------- parameters
    def _declare(self, name, default, description, **kwargs):
        return declare_checked(self, name, default, description, **kwargs)

    def _declare_all(self) -> None:
        rig = load_params()   # the rig's data sheet (flexcart_core's rig.yaml): the defaults below
        res, n_carts = rig.encoder_resolution, rig.n_carts
        self.kp = self._declare('kp', 20.0, 'proportional gain (V/m); > 0 unless allow_unstable',
                                floats=KP_RANGE, read_only=False)
        self.allow_unstable = self._declare('allow_unstable', False, 'accept kp <= 0 (no stable loop has '
                                            'Kp <= 0 on this plant; for experiments only)')
        self.kd = self._declare('kd', 1.0, 'derivative gain (V*s/m)', floats=KD_RANGE, read_only=False)
        self.tau = self._declare('tau', 0.005, 'derivative filter time constant (s)', floats=(1e-5, 10.0))
        self.pd_form = self._declare('pd_form', 'filtered-derivative',
                                     'filtered-derivative: Kp + Kd s/(tau s + 1); '
                                     'filtered-pd: (Kp + Kd s)/(tau s + 1)', choices=PD_FORMS)
        self.setpoint = self._declare('setpoint', 0.0, 'reference position of the last cart, from its '
                                      'start-up position (m); |setpoint| <= travel / 2 - '
                                      f'{SETPOINT_MARGIN:g} m', floats=SETPOINT_RANGE, read_only=False)
        self.travel = self._declare('travel', float(rig.travel), "the rig's travel between its end stops "
                                    '(m): bounds the setpoint and the encoder counts', floats=(1e-3, 100.0))
        self.max_sample_age = self._declare(
            'max_sample_age', 0.0, 'realtime: a tick whose newest encoder sample is older than this (by '
            'its stamp) is skipped (s); 0 = one controller period', floats=(0.0, 3600.0))
        self.max_speed = self._declare('max_speed', 10.0, 'fastest a cart can move (m/s): an encoder jump '
                                       'beyond it between two samples is refused', floats=(1e-3, 1e3))
        self.rate = self._declare('rate', 500.0, 'controller rate (Hz)', floats=(1.0, 100000.0))
        self.voltage_limit = self._declare('voltage_limit', 5.0, 'output saturation +-voltage_limit (V)',
                                           floats=(1e-3, 100.0))
        self.derivative_on = self._declare('derivative_on', 'error', "derivative on the 'error' or the "
                                           "'measurement' (no derivative kick)", choices=DERIVATIVE_ON)
        self.encoder_timeout = self._declare('encoder_timeout', 0.1, 'no encoder sample for this long '
                                             '-> 0 V (s, realtime)', floats=(1e-4, 3600.0))
        self.encoder_resolution = self._declare('encoder_resolution', float(res),
                                                'encoder resolution (m/count)', floats=(1e-12, 1.0))
        self.n_carts = self._declare('n_carts', int(n_carts), 'expected number of carts in EncoderCounts; '
                                     'the last one is controlled', ints=(1, 100))
        self.mode = self._declare('mode', 'lockstep', "'lockstep' (answer the plant's samples) or "
                                  "'realtime' (wall timer)", choices=MODES)
        self.plant_rate = self._declare('plant_rate', 1000.0, 'plant step rate (Hz); lockstep D = '
                                        'plant_rate / rate', floats=(1.0, 1e6))
        ratio = self.plant_rate / self.rate
        divisor = controller_divisor(self.plant_rate, self.rate)
        if self.mode == 'lockstep' and divisor is None:
            raise NodeConfigError(f'parameter rate: plant_rate / rate must be a positive integer, got '
                                  f'{self.plant_rate:g} / {self.rate:g} = {ratio:g}')
        self.decimation = divisor or max(1, int(round(ratio)))
        self.rate_limit = self._declare('rate_limit', 0.0, 'reference slew limit (m/s); 0 = none',
                                        floats=(0.0, 100.0))
        self.prefilter_tau = self._declare('prefilter_tau', 0.0, 'reference prefilter 1/(tau s + 1) time '
                                           'constant (s); 0 = none', floats=(0.0, 100.0))
        self.wait_subscribers = self._declare(
            'wait_subscribers', 1, 'hold commands (lockstep) or send none (realtime) until '
            'motor_command first has this many subscribers (plant [+ recorder])', ints=(0, 100))
        for name, value in (('kp', self.kp), ('setpoint', self.setpoint)):
            reason = self._implausible_parameter(name, value)
            if reason:
                raise NodeConfigError(f'parameter {name}: {reason}')
        declare_realtime_parameters(self, self.mode)
        if self.mode == 'realtime' and self.get_parameter('use_sim_time').value:
            raise NodeConfigError('parameter use_sim_time: must be false in realtime (the ticks and the '
                                  'command stamps follow the wall clock; no /clock is published)')
        refuse_unknown_parameters(self)

    def _implausible_parameter(self, name: str, value: float):
        """The reason `value` is refused for `name` (kp, setpoint), or None."""
        if name == 'kp' and not value > 0 and not self.allow_unstable:
            return (f'kp must be > 0, got {value:g} (no stable loop has Kp <= 0 on this plant; '
                    'set allow_unstable:=true at start-up to override)')
        limit = self.travel / 2 - SETPOINT_MARGIN
        if name == 'setpoint' and abs(value) > limit:
            return (f'setpoint {value:g} m is beyond the travel: |setpoint| must be <= {limit:g} m '
                    f'(half the {self.travel:g} m travel minus a {SETPOINT_MARGIN:g} m margin)')
        return None

    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {}
        for p in params:
            if p.name not in RUNTIME_PARAMETERS:
                if p.name == 'use_sim_time':
                    if p.value and self.mode == 'realtime':
                        return SetParametersResult(successful=False, reason='use_sim_time must be false in '
                                                   'realtime (no /clock; the command stamps follow the wall clock)')
                    continue
                return SetParametersResult(successful=False, reason=f'{p.name} is fixed at start-up; '
                                           f'only {", ".join(RUNTIME_PARAMETERS)} change at run time')
            v = p.value
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                return SetParametersResult(successful=False, reason=f'{p.name} must be a number, got {v!r}')
            v = float(v)
            lo, hi = {'kp': KP_RANGE, 'kd': KD_RANGE, 'setpoint': SETPOINT_RANGE}[p.name]
            if not math.isfinite(v) or not lo <= v <= hi:
                return SetParametersResult(successful=False,
                                           reason=f'{p.name} must be finite and within [{lo:g}, {hi:g}], got {v!r}')
            reason = self._implausible_parameter(p.name, v)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            changes[p.name] = v
        if 'kp' in changes or 'kd' in changes:
            self.pd.set_gains(kp=changes.get('kp'), kd=changes.get('kd'))
            self.kp, self.kd = self.pd.kp, self.pd.kd
        if 'setpoint' in changes:
            self.setpoint = changes['setpoint']
        if changes:
            self.get_logger().info('set ' + ', '.join(f'{k} = {v:g}' for k, v in changes.items()))
        return SetParametersResult(successful=True)

    # ---------------------------------------------------------------- encoder samples
    def _accept(self, msg: EncoderSample) -> bool:
        if len(msg.counts) != self.n_carts:
            self.rejected += 1
            self.refusals.refuse('EncoderCounts with the wrong number of carts',
                                 f'{len(msg.counts)} carts, expected {self.n_carts} (sample {msg.sample})')
            return False
        # One plant: the first source heard (EncoderCounts.header.frame_id, a token unique to
        # the plant process); another's samples are refused (a second plant, a graph on the same
        # domain) until the followed one has been silent for encoder_timeout.
        source = msg.frame_id
        now = time.monotonic()
        if source != self.plant_source:
            if self.plant_source is None or now - self.plant_heard > self.encoder_timeout:
                if self.plant_source is not None:
                    self.get_logger().warning(f'following encoder source {shown(source)} (the previous one, '
                                              f'{shown(self.plant_source)}, silent for {now - self.plant_heard:.3f} s)')
                self.plant_source = source
                self.last_accepted = None
            else:
                self.rejected += 1
                self.foreign += 1
                self.refusals.refuse('EncoderCounts from another source than the plant followed',
                                     f'source {shown(source)} (following {shown(self.plant_source)}, sample {msg.sample})')
                return False
        bad = self._implausible(msg)
        if bad is not None:
            self.rejected += 1
            self.implausible += 1
            self.refusals.refuse(*bad)
            return False
        self.plant_heard = now
        return True

    def _implausible(self, msg: EncoderSample):
        """(kind, detail) when the sample cannot be the rig's, else None. Accepted samples become
        the reference of the jump check; sample 0 (a new plant run) starts it afresh."""
        stamp_ns = msg.stamp_ns
        if stamp_ns < 0:
            return 'EncoderCounts stamped before the run', f'stamp {stamp_ns * 1e-9:.9g} s is negative'
        if self.mode == 'realtime':
            slack = int(self.encoder_timeout * 1e9)
            if stamp_ns < self.start_ns - slack:
                return ('EncoderCounts stamped before the run',
                        f'stamp {(stamp_ns - self.start_ns) * 1e-9:.6g} s before the controller started')
            if stamp_ns > time.time_ns() + slack:
                return ('EncoderCounts stamped in the future',
                        f'stamp {(stamp_ns - time.time_ns()) * 1e-9:.6g} s ahead of the controller clock')
        counts = list(msg.counts)
        if any(abs(c) * self.encoder_resolution > self.travel for c in counts):
            return ('EncoderCounts beyond the travel',
                    f'counts {counts} are more than the {self.travel:g} m travel from the start (sample {msg.sample})')
        k = int(msg.sample)
        if self.last_accepted is not None and k != 0:
            k0, c0 = self.last_accepted
            if k > k0:
                limit = self.max_speed * (k - k0) / self.plant_rate / self.encoder_resolution + JUMP_MARGIN
                jump = max(abs(a - b) for a, b in zip(counts, c0))
                if jump > limit:
                    return ('EncoderCounts jumping faster than a cart can move',
                            f'{jump} counts in {k - k0} sample(s) (at most {limit:.0f} at {self.max_speed:g} m/s; '
                            f'sample {k})')
        if self.last_accepted is None or k == 0 or k > self.last_accepted[0]:
            self.last_accepted = (k, counts)
        return None

    def _on_encoder(self, data: bytes) -> None:
        self._handle_encoder(data)
        if self.mode == 'realtime' or not alone_in_executor(self):
            self._drain_encoder()
            return
        # Lockstep fast path: wait for the plant's next samples right here, for one slice of
        # wall time, instead of one executor round per sample (see flexcart_runtime.direct_wait);
        # timers and parameter changes are served when the slice ends.
        self.direct_encoder.take_until(time.monotonic() + DIRECT_SLICE, self._handle_encoder)

    def _drain_encoder(self) -> None:
        # Take what else is already queued without a round through the executor; same order,
        # same handling (the newest sample wins in realtime: a backlog is worked off at once).
        for _ in range(10 * ENCODER_QOS.depth):
            got = self.direct_encoder.take(0.0)
            if got is None:
                break
            self._handle_encoder(got)

    def _handle_encoder(self, data: bytes) -> None:
        try:
            msg = read_encoder_counts(data, EncoderCounts)
        except ValueError as exc:
            self.rejected += 1
            self.implausible += 1
            self.refusals.refuse('EncoderCounts that cannot be read', str(exc))
            return
        if not self._accept(msg):
            return
        if self.mode == 'realtime':
            stamp_ns = msg.stamp_ns
            if self.latest_wall is not None and stamp_ns < self.latest_stamp_ns and msg.sample != 0:
                return                     # older than the one held: the newest wins
            self.latest_counts = msg.counts
            self.latest_sample = msg.sample
            self.latest_wall = time.monotonic()
            self.latest_stamp_ns = stamp_ns
            return
        k = msg.sample
        if k % self.decimation != 0:
            return
        if self.answered_sample is not None and k <= self.answered_sample:
            if k == self.answered_sample:
                self._send(k, self.answered_voltage, msg)   # duplicate: same answer
                return
            if k != 0:
                return                                                    # stale duplicate
            self.pd.reset()                                               # a new run started
            self.shaper.reset()
            self.get_logger().info('sample 0 again: a new plant run, controller reset')
        u = self.pd.update(self._reference(), position_from_counts(msg.counts[-1], self.encoder_resolution))
        self.answered_sample, self.answered_voltage = k, u
        self.answered_stamp_ns = msg.stamp_ns
        self._send(k, u, msg)

    def _reference(self) -> float:
        return self.shaper.update(self.setpoint) if self.shaper.active else self.setpoint

    def _send(self, sample: int, voltage: float, answered: EncoderSample) -> None:
        """The command for `sample`, stamped with the stamp of the sample it answers."""
        cmd = self.command_wire.pack(answered.sec, answered.nanosec, float(voltage), int(sample))
        if not self.readers_matched:
            self.deferred.append(cmd)
            self._flush_deferred()
            return
        self.pub.publish(cmd)
        self.commands_sent += 1

    def _motor_command_readers_matched(self) -> bool:
        """motor_command has had its wait_subscribers readers (latched: a reader lost mid-run, a
        recorder that died, must not hold the plant's commands)."""
        if not self.readers_matched and self.pub.get_subscription_count() >= self.wait_subscribers:
            self.readers_matched = True
            if self.mode == 'realtime':
                self.get_logger().info(f'motor_command has {self.wait_subscribers} reader(s): commanding')
        return self.readers_matched

    def _flush_deferred(self) -> None:
        """Until motor_command first has its wait_subscribers readers, hold the commands; then
        send what waited, in order, and from then on send at once."""
        if self.readers_matched or not self._motor_command_readers_matched():
            return                     # flushed already, or not yet
        for cmd in self.deferred:
            self.pub.publish(cmd)
            self.commands_sent += 1
        self.deferred = []
        self.timer.cancel()            # its one job is done: one executor round fewer per slice

    # ---------------------------------------------------------------- realtime
    # The ticks are a grid on the steady clock, tick i at tick_t0 + i / rate, counted like the
    # plant counts its samples: the rclpy timer (at `rate`) runs the tick that is due, late
    # ticks are skipped (and counted), never bunched. Alone in its executor the node then stays
    # in the callback for a slice of wall time, sleeping until each tick in a wait on `encoder`
    # (taking samples the moment they arrive) rather than one executor round per sample.
    def _on_timer(self) -> None:
        now = time.monotonic()
        if self.tick_t0 is None:
            self.tick_t0 = now
        self._run_due_tick(now)
        if not alone_in_executor(self):
            return
        end = now + DIRECT_SLICE
        while self.context.ok():
            due_at = self.tick_t0 + self.ticks / self.rate
            if due_at > end:
                break
            self.direct_encoder.take_until(due_at, self._handle_encoder)
            self._run_due_tick(time.monotonic())

    def _run_due_tick(self, now: float) -> None:
        index = int((now - self.tick_t0) * self.rate)    # the latest tick that is due
        if index < self.ticks:
            return
        if index > self.ticks:
            self.skipped_ticks += index - self.ticks
        if now - (self.tick_t0 + index / self.rate) > 0.5 / self.rate:
            self.late_ticks += 1
        self.ticks = index + 1
        self._tick()

    def _tick(self) -> None:
        # The freshest sample: one that arrived since the executor last ran the encoder callback
        # would otherwise wait for the next tick.
        self._drain_encoder()
        if not self._motor_command_readers_matched():
            # No command, no PD update, until motor_command has its readers by this writer's own
            # count: a reader that has matched this writer may not yet be matched by it (the two
            # sides are discovered apart), and would miss the first commands, the step's kick.
            if self.latest_wall is not None and not self.waiting_logged:
                self.waiting_logged = True
                self.get_logger().info(
                    f'encoder samples arrive; no command until motor_command has {self.wait_subscribers} '
                    f'reader(s) (now {self.pub.get_subscription_count()})')
            return
        # Ages by the samples' stamps (the plant's clock, this host's system time).
        now_ns = time.time_ns()
        age_ns = None if self.latest_wall is None else now_ns - self.latest_stamp_ns
        stale = age_ns is None or age_ns > self.encoder_timeout * 1e9
        if stale:
            if self.latest_wall is not None:
                self.timed_out_ticks += 1      # (not before the first sample: nothing was late yet)
            if not self.encoder_lost:
                self.get_logger().warning(
                    f'no encoder sample for {self.encoder_timeout:g} s: commanding 0 V')
                self.encoder_lost = True
            u = 0.0
        elif self.used_stamp_ns == self.latest_stamp_ns or (
                self.max_sample_age_s > 0 and age_ns > self.max_sample_age_s * 1e9):
            # No sample since the one used last, or the newest is older than max_sample_age (one
            # controller period by default): never act on it (again). No command this tick; the
            # plant holds the last one, and goes to 0 V after its command_timeout.
            self.stale_ticks += 1
            return
        else:
            if self.encoder_lost:
                self.get_logger().info('encoder samples again: control resumes')
                self.encoder_lost = False
            y = position_from_counts(self.latest_counts[-1], self.encoder_resolution)
            r = self._reference()
            gap_ns = None if self.used_stamp_ns is None else self.latest_stamp_ns - self.used_stamp_ns
            if gap_ns is not None and gap_ns > self.encoder_timeout * 1e9:
                # A gap longer than encoder_timeout (this node or the plant was stopped): restart
                # the PD at rest at the present error, no derivative kick from the state frozen
                # across the gap. (The first sample of a run starts from rest, as offline.)
                self.restarts += 1
                self.get_logger().info(f'PD restarted after a {gap_ns * 1e-9:.3f} s gap in the encoder samples')
                self.pd.restart(r, y)
            elif gap_ns is not None:
                # Ticks went by without a usable sample: advance the PD through them with the
                # measurement interpolated linearly between the samples (what its ramp-invariant
                # discretization assumes), so the derivative is not n times too large.
                n = int(round(gap_ns * 1e-9 * self.rate))
                for i in range(1, n):
                    self.pd.update(r, self.used_y + (y - self.used_y) * i / n)
            self.used_stamp_ns = self.latest_stamp_ns
            self.used_y = y
            u = self.pd.update(r, y)
        # Stamped with the tick's time, the one the sample's age was judged at (system time:
        # use_sim_time is refused in realtime), so stamp - sample stamp <= max_sample_age.
        self.pub.publish(self.command_wire.pack(*divmod(now_ns, 1_000_000_000), float(u), int(self.latest_sample)))
        self.commands_sent += 1
        if not stale:
            self._track_phase(now_ns)

    def _track_phase(self, now_ns: int) -> None:
        """Keep the ticks half a plant period after the plant's samples.

        At an arbitrary phase a tick finds the newest sample anywhere between 0 and one plant
        period old (plus transport), and a tick that races a sample's arrival often uses the one
        before. The samples' stamps say when the plant took them (same host, same system clock as
        this node's stamps), so each tick measures its phase on the plant's sample grid,
        (now - stamp of the newest sample) mod the plant period. Every PHASE_WINDOW ticks the
        circular mean of those phases is compared with PHASE_TARGET (half a period: measured
        best, as later only waits longer for the same late samples); more than PHASE_TOLERANCE
        of a period off, the tick grid moves later by the difference (mod one plant period).
        The rate stays `rate`: only the phase moves. (On two hosts with offset clocks this
        settles on some phase: no worse than none.)
        """
        period_ns = 1e9 / self.plant_rate
        angle = 2.0 * math.pi * ((now_ns - self.latest_stamp_ns) % period_ns) / period_ns
        self.phase_sum[0] += math.cos(angle)
        self.phase_sum[1] += math.sin(angle)
        self.phase_count += 1
        if self.phase_count < PHASE_WINDOW:
            return
        mean = (math.atan2(self.phase_sum[1], self.phase_sum[0]) / (2.0 * math.pi)) % 1.0  # periods
        self.phase_sum, self.phase_count = [0.0, 0.0], 0
        error = mean - PHASE_TARGET
        if abs(error) > PHASE_TOLERANCE:
            self.tick_t0 += ((-error) % 1.0) / self.plant_rate
            self.phase_moves += 1


def main(args=None) -> int:
    return run_node(PDControllerNode, 'pd_controller', args)


if __name__ == '__main__':
    sys.exit(main())
