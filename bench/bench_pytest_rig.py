"""Benchmark of the pytest rig (flexcart_tools.graph.rig_harness, the `flexcart_rig` fixture).

Prints, median of --repeats runs each, all in this one process run:
- the floor: a bare ping-pong of the project's messages in one process and one executor
  (EncoderCounts -> MotorCommand -> next EncoderCounts, reliable QoS), ms per round trip, with
  the EventsExecutor and the SingleThreadedExecutor, and what that floor makes of a 500 Hz
  lockstep run (controller ticks x round trip);
- the fixture set-up (FlexcartRig(): Context, domain probe, recorder) and teardown (close());
- a --seconds run (default 5 s) of a user-style P node through the rig: wall s from run() to the
  returned arrays, CPU s of the process, and the ratio to the floor's figure for the same ticks.

Run: cd /work/main && eval "$(tools/flexcart env)" && python bench/bench_pytest_rig.py [--repeats 3]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT / 'tools', ROOT / 'ros2_ws' / 'src' / 'flexcart_plant', ROOT / 'ros2_ws' / 'src' / 'flexcart_controller'):
    sys.path.insert(0, str(p))

import rclpy  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.task import Future  # noqa: E402

from flexcart_msgs.msg import EncoderCounts, MotorCommand  # noqa: E402

from flexcart_tools.graph.rig_harness import FlexcartRig, _init_context, _make_executor, pick_domain_id  # noqa: E402

QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
RES = 2.275e-5


class UserP(Node):
    def __init__(self, context, kp=20.0, setpoint=0.01):
        super().__init__('bench_user_p', context=context)
        self.kp, self.setpoint = kp, setpoint
        self.pub = self.create_publisher(MotorCommand, 'motor_command', QOS)
        self.create_subscription(EncoderCounts, 'encoder', self.on_encoder, QOS)

    def on_encoder(self, msg):
        if msg.sample % 2:
            return
        cmd = MotorCommand()
        cmd.sample = msg.sample
        cmd.voltage = min(5.0, max(-5.0, self.kp * (self.setpoint - msg.counts[-1] * RES)))
        self.pub.publish(cmd)


def ping_pong(kind: str, round_trips: int) -> float:
    """s per round trip of EncoderCounts -> MotorCommand in one process and one executor."""
    ctx = _init_context(pick_domain_id())
    plant = Node('pp_plant', context=ctx)
    ctrl = Node('pp_ctrl', context=ctx)
    enc_pub = plant.create_publisher(EncoderCounts, 'encoder', QOS)
    cmd_pub = ctrl.create_publisher(MotorCommand, 'motor_command', QOS)
    done = Future()
    state = {'k': 0, 't0': None}

    def on_enc(msg):
        c = MotorCommand()
        c.sample = msg.sample
        cmd_pub.publish(c)

    def on_cmd(msg):
        if msg.sample != state['k']:
            return
        state['k'] += 1
        if state['k'] == 1:
            state['t0'] = time.perf_counter()
        if state['k'] > round_trips:
            state['t1'] = time.perf_counter()
            done.set_result(True)
            return
        e = EncoderCounts()
        e.sample = state['k']
        e.counts = [0, 0]
        enc_pub.publish(e)

    ctrl.create_subscription(EncoderCounts, 'encoder', on_enc, QOS)
    plant.create_subscription(MotorCommand, 'motor_command', on_cmd, QOS)
    ex = _make_executor(kind, ctx)
    ex.add_node(plant)
    ex.add_node(ctrl)
    while enc_pub.get_subscription_count() < 1 or cmd_pub.get_subscription_count() < 1:
        time.sleep(0.005)
    first = EncoderCounts()
    first.counts = [0, 0]
    enc_pub.publish(first)
    while not done.done():
        ex.spin_until_future_complete(done, timeout_sec=1.0)
    per = (state['t1'] - state['t0']) / round_trips
    ex.shutdown(timeout_sec=1.0)
    plant.destroy_node()
    ctrl.destroy_node()
    rclpy.shutdown(context=ctx)
    return per


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--seconds', type=float, default=5.0)
    ap.add_argument('--round-trips', type=int, default=3000)
    args = ap.parse_args()
    ticks = int(round(args.seconds * 500))

    floor = {kind: [] for kind in ('events', 'single')}
    setup, teardown, wall, cpu = [], [], [], []
    for _ in range(args.repeats):
        # Interleaved: the floor and the rig see the same minute of the machine.
        for kind in floor:
            floor[kind].append(ping_pong(kind, args.round_trips))
        t0 = time.perf_counter()
        rig = FlexcartRig()
        rig.add_node(UserP(rig.context))
        setup.append(time.perf_counter() - t0)
        c0, t0 = time.process_time(), time.perf_counter()
        run = rig.run(args.seconds)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        assert run.commands.size == ticks
        t0 = time.perf_counter()
        rig.close()
        teardown.append(time.perf_counter() - t0)

    med = statistics.median
    print(f'pytest rig benchmark, median of {args.repeats} (each value: min-max)')
    for kind, v in floor.items():
        print(f'  floor, one process, {kind:6s} executor: {1e3 * med(v):.3f} ms per round trip '
              f'({1e3 * min(v):.3f}-{1e3 * max(v):.3f}); {ticks} ticks = {med(v) * ticks:.3f} s')
    ev = med(floor['events']) * ticks
    print(f'  fixture set-up (FlexcartRig() + add_node): {med(setup):.3f} s ({min(setup):.3f}-{max(setup):.3f})')
    print(f'  fixture teardown (close()):                {med(teardown):.3f} s ({min(teardown):.3f}-{max(teardown):.3f})')
    print(f'  {args.seconds:g} s run of a user P node: {med(wall):.3f} s wall ({min(wall):.3f}-{max(wall):.3f}), '
          f'{med(cpu):.3f} s CPU; {args.seconds / med(wall):.1f}x real time; '
          f'{med(wall) / ev:.1f}x the events floor for {ticks} ticks')


if __name__ == '__main__':
    main()
