"""The PD controller node: non-collocated PD on the last (passive) cart's encoder.

A thin ROS shell around `flexcart_controller.pd.DiscretePD` (ramp-invariant discretization of
the filtered PD, saturated at +-voltage_limit): EncoderCounts in, MotorCommand out.

Topics (relative): subscribes `encoder` (flexcart_msgs/EncoderCounts), publishes
`motor_command` (flexcart_msgs/MotorCommand).

Modes:
    realtime  ticks on a grid at `rate` on the steady clock (an rclpy timer runs the due tick;
              a late one is skipped, never bunched) compute u from the latest encoder sample;
              the grid's phase is kept half a plant period after the plant's samples
              (_track_phase). No sample for `encoder_timeout` (s) -> 0 V, logged once (and again
              when samples come back).
    lockstep  every encoder sample k with k % D == 0 (D = plant_rate / rate) is answered with
              MotorCommand.sample = k, computed from that sample's counts: exactly the offline loop
              `if k % D == 0: u = pd.update(r, counts[-1] * resolution)`. A duplicate of a sample
              already answered is answered again with the same voltage (no second PD update), so
              the plant may re-publish a pending sample safely.
Run-time changes (validated, the old value kept on refusal): kp, kd, setpoint.
Alone in its executor the node waits for samples outside the executor for 20 ms slices
(flexcart_plant.direct_wait); a parameter change then takes effect within one slice.
"""
from __future__ import annotations

import math
import sys
import time

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from flexcart_msgs.msg import EncoderCounts, MotorCommand

from flexcart_plant.direct_wait import DirectWait, alone_in_executor
from flexcart_plant.node_main import run_node
from flexcart_plant.node_params import NodeConfigError, declare_checked

from .pd import DERIVATIVE_ON, PD_FORMS, DiscretePD, SetpointShaper

ENCODER_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
COMMAND_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
MODES = ('lockstep', 'realtime')
RUNTIME_PARAMETERS = ('kp', 'kd', 'setpoint')
# Declared ranges (also the run-time validation).
KP_RANGE = (-1000.0, 1000.0)     # V/m
KD_RANGE = (-100.0, 100.0)       # V*s/m
SETPOINT_RANGE = (-0.5, 0.5)     # m (the travel is 0.814 m)
PHASE_TARGET = 0.5               # realtime: tick phase on the sample grid (plant periods after a sample)
PHASE_WINDOW = 250               # realtime: ticks per phase check (0.5 s at 500 Hz)
PHASE_TOLERANCE = 0.2            # realtime: phase error (plant periods) that moves the tick grid
DIRECT_SLICE = 0.02              # s wall of lockstep samples taken outside the executor per callback


def _default_resolution() -> tuple[float, int]:
    """(encoder_resolution m/count, n_carts) from the shipped params file, if it can be found."""
    try:
        from flexcart_plant.params import load_params
        p = load_params()
        return p.encoder_resolution, p.n_carts
    except Exception:  # no flexcart_plant on the path: the rig's values
        return 2.275e-5, 2


class PDControllerNode(Node):
    def __init__(self, **kwargs):
        super().__init__('flexcart_pd_controller', **kwargs)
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

        self.pub = self.create_publisher(MotorCommand, 'motor_command', COMMAND_QOS)
        self.sub = self.create_subscription(EncoderCounts, 'encoder', self._on_encoder, ENCODER_QOS)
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
        self.rejected = 0                  # EncoderCounts with the wrong number of carts
        self._rejecting = False
        self.answered_sample = None        # lockstep: last sample answered, and its command
        self.answered_voltage = 0.0
        self.deferred = []                 # lockstep: commands waiting for subscribers
        self.commands_sent = 0

        if self.mode == 'realtime':
            self.timer = self.create_timer(1.0 / self.rate, self._on_timer, clock=self.wall)
        else:
            self.timer = self.create_timer(0.005, self._flush_deferred, clock=self.wall)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f'PD up: kp {self.kp:g} V/m, kd {self.kd:g} V*s/m, tau {self.tau:g} s, {self.pd_form}, '
            f'setpoint {self.setpoint:g} m, {self.rate:g} Hz, mode {self.mode}'
            + (f' (D = {self.decimation})' if self.mode == 'lockstep' else ''))

    def destroy_node(self):
        self.direct_encoder.destroy()
        super().destroy_node()

    # ---------------------------------------------------------------- parameters
    def _declare(self, name, default, description, **kwargs):
        return declare_checked(self, name, default, description, **kwargs)

    def _declare_all(self) -> None:
        res, n_carts = _default_resolution()
        self.kp = self._declare('kp', 20.0, 'proportional gain (V/m)', floats=KP_RANGE, read_only=False)
        self.kd = self._declare('kd', 1.0, 'derivative gain (V*s/m)', floats=KD_RANGE, read_only=False)
        self.tau = self._declare('tau', 0.005, 'derivative filter time constant (s)', floats=(1e-5, 10.0))
        self.pd_form = self._declare('pd_form', 'filtered-derivative',
                                     'filtered-derivative: Kp + Kd s/(tau s + 1); '
                                     'filtered-pd: (Kp + Kd s)/(tau s + 1)', choices=PD_FORMS)
        self.setpoint = self._declare('setpoint', 0.0, 'reference position of the last cart, from its '
                                      'start-up position (m)', floats=SETPOINT_RANGE, read_only=False)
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
        if self.mode == 'lockstep' and (abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1):
            raise NodeConfigError(f'parameter rate: plant_rate / rate must be a positive integer, got '
                                  f'{self.plant_rate:g} / {self.rate:g} = {ratio:g}')
        self.decimation = max(1, int(round(ratio)))
        self.rate_limit = self._declare('rate_limit', 0.0, 'reference slew limit (m/s); 0 = none',
                                        floats=(0.0, 100.0))
        self.prefilter_tau = self._declare('prefilter_tau', 0.0, 'reference prefilter 1/(tau s + 1) time '
                                           'constant (s); 0 = none', floats=(0.0, 100.0))
        self.wait_subscribers = self._declare(
            'wait_subscribers', 1, 'lockstep: hold commands until motor_command has this many '
            'subscribers (plant [+ recorder])', ints=(0, 100))

    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {}
        for p in params:
            if p.name not in RUNTIME_PARAMETERS:
                if p.name == 'use_sim_time':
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
    def _accept(self, msg: EncoderCounts) -> bool:
        if len(msg.counts) != self.n_carts:
            self.rejected += 1
            if not self._rejecting:
                self.get_logger().warning(f'rejected EncoderCounts with {len(msg.counts)} carts (expected '
                                          f'{self.n_carts}); {self.rejected} rejected so far')
                self._rejecting = True
            return False
        self._rejecting = False
        return True

    def _on_encoder(self, msg: EncoderCounts) -> None:
        self._handle_encoder(msg)
        if self.mode == 'realtime' or not alone_in_executor(self):
            self._drain_encoder()
            return
        # Lockstep fast path: wait for the plant's next samples right here, for one slice of
        # wall time, instead of one executor round per sample (see flexcart_plant.direct_wait);
        # timers, parameter changes and /clock are served when the slice ends.
        self.direct_encoder.take_until(time.monotonic() + DIRECT_SLICE, self._handle_encoder)

    def _drain_encoder(self) -> None:
        # Take what else is already queued without a round through the executor; same order,
        # same handling.
        for _ in range(64):
            got = self.direct_encoder.take(0.0)
            if got is None:
                break
            self._handle_encoder(got)

    def _handle_encoder(self, msg: EncoderCounts) -> None:
        if not self._accept(msg):
            return
        if self.mode == 'realtime':
            self.latest_counts = msg.counts
            self.latest_sample = msg.sample
            self.latest_wall = time.monotonic()
            self.latest_stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            return
        k = msg.sample
        if k % self.decimation != 0:
            return
        if self.answered_sample is not None and k <= self.answered_sample:
            if k == self.answered_sample:
                self._send(k, self.answered_voltage, msg.header.stamp)   # duplicate: same answer
                return
            if k != 0:
                return                                                    # stale duplicate
            self.pd.reset()                                               # a new run started
            self.shaper.reset()
            self.get_logger().info('sample 0 again: a new plant run, controller reset')
        u = self.pd.update(self._reference(), msg.counts[-1] * self.encoder_resolution)
        self.answered_sample, self.answered_voltage = k, u
        self._send(k, u, msg.header.stamp)

    def _reference(self) -> float:
        return self.shaper.update(self.setpoint) if self.shaper.active else self.setpoint

    def _send(self, sample: int, voltage: float, stamp) -> None:
        cmd = MotorCommand()
        cmd.header.stamp = stamp
        cmd.voltage = float(voltage)
        cmd.sample = int(sample)
        if self.deferred or (self.wait_subscribers > 0
                             and self.pub.get_subscription_count() < self.wait_subscribers):
            self.deferred.append(cmd)
            return
        self.pub.publish(cmd)
        self.commands_sent += 1

    def _flush_deferred(self) -> None:
        if self.deferred and self.pub.get_subscription_count() >= self.wait_subscribers:
            for cmd in self.deferred:
                self.pub.publish(cmd)
                self.commands_sent += 1
            self.deferred = []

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
        self.ticks = index + 1
        self._tick()

    def _tick(self) -> None:
        # The freshest sample: one that arrived since the executor last ran the encoder callback
        # would otherwise wait for the next tick.
        self._drain_encoder()
        stale = self.latest_wall is None or time.monotonic() - self.latest_wall > self.encoder_timeout
        if stale:
            if not self.encoder_lost:
                self.get_logger().warning(
                    f'no encoder sample for {self.encoder_timeout:g} s: commanding 0 V')
                self.encoder_lost = True
            u = 0.0
        else:
            if self.encoder_lost:
                self.get_logger().info('encoder samples again: control resumes')
                self.encoder_lost = False
            u = self.pd.update(self._reference(), self.latest_counts[-1] * self.encoder_resolution)
        now = self.get_clock().now()
        cmd = MotorCommand()
        cmd.header.stamp = now.to_msg()
        cmd.voltage = float(u)
        cmd.sample = int(self.latest_sample)
        self.pub.publish(cmd)
        self.commands_sent += 1
        if not stale:
            self._track_phase(now.nanoseconds)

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
