"""Benchmark of the node graph (separate processes, Fast DDS on loopback).

Lockstep (1 kHz plant / 500 Hz controller): simulated seconds per wall second with and
without the recorder (target >= 3x, aim 10x), each run --repeats times (the figures move by
+-15 % between runs on this 2-core VM; the median is the figure), CPU per process, and where
the time of one controller tick goes: the pure compute (Rig.step x2 + DiscretePD.update), the
plant's message building and publishing measured in this process without subscribers, and
what is left, which is the middleware: delivery to the other processes and their wake-ups.
Realtime: achieved rates of encoder and motor_command (target within 1 %), period jitter
p50/p99, encoder-to-command age p50/p99 (MotorCommand stamp minus the stamp of the encoder
sample it was computed from: transport latency plus the wait for the 500 Hz timer), messages
lost (sample gaps), CPU per process.

    python bench/bench_graph.py [--lockstep-seconds 10] [--repeats 3] [--realtime-seconds 60]
"""
import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))

from flexcart_tools.bags import load_run  # noqa: E402
from flexcart_tools.launcher import run_graph  # noqa: E402

KP, KD, STEP = 20.0, 1.0, 0.01


def compute_cost(ticks: int = 5000) -> float:
    """Wall s per controller tick of the pure core: 2 Rig steps + 1 PD update."""
    from flexcart_controller.pd import DiscretePD
    from flexcart_plant.params import load_params
    from flexcart_plant.rig import Rig
    rig = Rig(load_params())
    pd = DiscretePD(KP, KD)
    t0 = time.perf_counter()
    for _ in range(ticks):
        u = pd.update(STEP, rig.encoder_counts()[-1] * 2.275e-5)
        rig.step(u)
        rig.step(u)
    return (time.perf_counter() - t0) / ticks


def plant_side_costs(n: int = 3000) -> dict:
    """Wall s, in this process, of what the plant does per sample besides waiting: a rig step,
    building the sample's messages, publishing encoder and plant_state with no subscriber."""
    import rclpy
    from flexcart_plant.plant_node import PlantNode
    rclpy.init()
    node = PlantNode()
    try:
        out = {}
        t0 = time.perf_counter()
        for _ in range(n):
            node.rig.step(1.0)
        out['rig step'] = (time.perf_counter() - t0) / n
        t0 = time.perf_counter()
        for _ in range(n):
            st, enc = node._sample_messages(controller_tick=True)
        out['build messages'] = (time.perf_counter() - t0) / n
        t0 = time.perf_counter()
        for _ in range(n):
            node.pub_encoder.publish(enc)
            node.pub_state.publish(st)
        out['publish encoder + plant_state, no subscriber'] = (time.perf_counter() - t0) / n
        return out
    finally:
        node.destroy_node()
        rclpy.shutdown()


def lockstep(seconds: float, bag_dir: Path | None, repeats: int) -> float | None:
    speeds = []
    for i in range(repeats):
        bag = bag_dir / f'lockstep-{i}' if bag_dir else None
        r = run_graph(KP, KD, STEP, seconds, mode='lockstep', bag=bag, progress=False)
        if not r.ok:
            print(f'  lockstep run failed: {r.failed}: {r.message}')
            return None
        speed = r.sim_time / r.sim_wall_time
        speeds.append(speed)
        ticks = r.sim_time * 500
        cpu = ', '.join(f'{k} {v:.2f} s ({100 * v / r.wall_time:.0f} %)' for k, v in r.cpu_seconds.items())
        print(f'  {"with" if bag else "without"} recorder: {r.sim_time:g} sim s in {r.sim_wall_time:.2f} wall s '
              f'(first to last sample) = {speed:.2f}x real time; {1e3 * r.sim_wall_time / ticks:.3f} ms wall per '
              f'controller tick; {r.wall_time:.2f} s with start-up and shutdown')
        print(f'    CPU (incl. start-up ~0.5 s each): {cpu}')
        if bag:
            d = load_run(bag)
            print(f'    bag: {d.samples}, complete {d.complete}, problems {d.problems or "none"}')
    median = float(np.median(speeds))
    print(f'  => {"with" if bag_dir else "without"} recorder: median {median:.2f}x real time '
          f'(min {min(speeds):.2f}x, max {max(speeds):.2f}x, {repeats} runs)')
    return median


def _period_stats(stamps_s: np.ndarray, nominal: float) -> str:
    dt = np.diff(stamps_s)
    jitter = np.abs(dt - nominal) * 1e3
    return (f'rate {1.0 / np.mean(dt):.1f} Hz ({100 * (1 / np.mean(dt) * nominal - 1):+.2f} %), '
            f'jitter p50 {np.percentile(jitter, 50):.3f} ms p99 {np.percentile(jitter, 99):.3f} ms, '
            f'max period {1e3 * dt.max():.1f} ms')


def realtime(seconds: float, bag: Path) -> None:
    r = run_graph(KP, KD, STEP, seconds, mode='realtime', bag=bag, progress=False)
    if not r.ok:
        print(f'  realtime run failed: {r.failed}: {r.message}')
        return
    d = load_run(bag)
    enc, cmd, st = d.encoder, d.command, d.state
    # Skip the first 2 s (controller start-up, discovery).
    e_mask = enc['t'] > 2.0
    # ... and the commands after the plant's last sample (the controller runs on until stopped).
    c_mask = (cmd['t'] > 2.0) & (cmd['t'] <= enc['t'][-1])
    print(f'  {r.sim_time:g} s of plant samples in {r.wall_time:.2f} s wall')
    print(f'  encoder:       {_period_stats(enc["t"][e_mask], 1e-3)}')
    print(f'  motor_command: {_period_stats(cmd["t"][c_mask], 2e-3)}')
    stamp_of = dict(zip(enc['sample'].tolist(), enc['t'].tolist()))
    ages = np.array([tc - stamp_of[k] for tc, k in zip(cmd['t'][c_mask], cmd['sample'][c_mask]) if k in stamp_of])
    print(f'  encoder-to-command age: p50 {1e3 * np.percentile(ages, 50):.3f} ms, '
          f'p99 {1e3 * np.percentile(ages, 99):.3f} ms, max {1e3 * ages.max():.3f} ms')
    for name, s in (('encoder', enc['sample']), ('plant_state', st['sample'])):
        expected = int(s[-1] - s[0] + 1)
        print(f'  lost {name}: {expected - s.size} of {expected} (recorder side)')
    timed_out = int(np.count_nonzero(st['timed_out'][st['t'] > 1.0]))
    print(f'  plant samples at 0 V for command timeout after the first second: {timed_out}')
    cpu = ', '.join(f'{k} {100 * v / r.wall_time:.0f} %' for k, v in r.cpu_seconds.items())
    print(f'  CPU per process (of one core): {cpu}')


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--lockstep-seconds', type=float, default=10.0)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--realtime-seconds', type=float, default=60.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix='flexcart-bench-graph-'))
    cost = compute_cost()
    print(f'pure compute per controller tick (2 rig steps + PD): {1e6 * cost:.1f} us '
          f'(alone it would run {2e-3 / cost:.0f}x real time)')
    plant = plant_side_costs()
    print('plant, per sample, in this process: ' + ', '.join(f'{k} {1e6 * v:.1f} us' for k, v in plant.items()))
    if args.lockstep_seconds > 0:
        print('lockstep 1 kHz / 500 Hz:')
        lockstep(args.lockstep_seconds, None, args.repeats)
        median = lockstep(args.lockstep_seconds, tmp, args.repeats)
        if median:
            tick = 2e-3 / median
            own = 2 * sum(plant.values()) + cost / 2
            print(f'  where a controller tick goes (with recorder, median): {1e3 * tick:.3f} ms wall; the '
                  f'plant\'s own Python for 2 samples + the PD {1e3 * own:.3f} ms; the rest '
                  f'({1e3 * (tick - own):.3f} ms) is middleware: 10 deliveries a tick (encoder x2 to 2 '
                  f'readers, plant_state x2, /clock x2 readers, motor_command x2 readers) and the '
                  f'wake-ups of 3 processes sharing 2 cores')
    if args.realtime_seconds > 0:
        print(f'realtime {args.realtime_seconds:g} s:')
        realtime(args.realtime_seconds, tmp / 'realtime')
    return 0


if __name__ == '__main__':
    sys.exit(main())
