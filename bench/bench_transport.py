"""What carrying user data over UDP instead of Fast DDS's shared memory costs the graph.

The nodes' profile (rosenv.fastdds_profiles) keeps user data off shared memory, because a
SIGKILLed node can leave its shared-memory port locked and silence its peers for seconds (issue
17). This measures the price side by side in one run, interleaved run by run: lockstep speed
with the recorder (simulated s per wall s, first to last plant sample) and realtime
encoder-to-command age, UDP vs shared memory, median of --repeats runs each; the ratio is the
figure (the machine's speed drifts within an hour).

    python bench/bench_transport.py [--repeats 3] [--lockstep-seconds 10] [--realtime-seconds 10]
"""
import argparse
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))

from flexcart_tools.bags import load_run  # noqa: E402
from flexcart_tools.graph.launcher import run_graph  # noqa: E402

KP, KD, STEP = 20.0, 1.0, 0.01
TRANSPORTS = {'udp': False, 'shared memory': True}
REALTIME_SETTLE = 2.0    # s of a realtime run left out of the ages (start-up)


def lockstep_speed(seconds: float, bag: Path, shared_memory: bool) -> float:
    r = run_graph(KP, KD, STEP, seconds, mode='lockstep', bag=bag, progress=False, shared_memory=shared_memory)
    if not r.ok:
        raise RuntimeError(f'lockstep run failed: {r.failed}: {r.message}')
    if r.sim_wall_time <= 0:   # the watcher saw the first and the last sample at once
        raise RuntimeError(f'a {seconds:g} s lockstep run is too short to time: use a longer --lockstep-seconds')
    return r.sim_time / r.sim_wall_time


def realtime_figures(seconds: float, bag: Path, shared_memory: bool) -> tuple[float, float]:
    """(encoder-to-command age p99 s, fraction of plant samples at 0 V for a command timeout after 1 s)."""
    r = run_graph(KP, KD, STEP, seconds, mode='realtime', bag=bag, progress=False, shared_memory=shared_memory)
    if not r.ok:
        raise RuntimeError(f'realtime run failed: {r.failed}: {r.message}')
    d = load_run(bag)
    enc, cmd = d.encoder, d.command
    mask = (cmd['t'] > REALTIME_SETTLE) & (cmd['t'] <= enc['t'][-1])
    stamp_of = dict(zip(enc['sample'].tolist(), enc['t'].tolist()))
    ages = [tc - stamp_of[k] for tc, k in zip(cmd['t'][mask], cmd['sample'][mask]) if k in stamp_of]
    after = d.state['timed_out'][d.state['t'] > 1.0]
    return float(np.percentile(ages, 99)), float(np.mean(after))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--lockstep-seconds', type=float, default=10.0)
    ap.add_argument('--realtime-seconds', type=float, default=10.0)
    args = ap.parse_args()
    if 0 < args.realtime_seconds <= REALTIME_SETTLE:
        ap.error(f'--realtime-seconds must be over {REALTIME_SETTLE:g} (the ages are taken after the first '
                 f'{REALTIME_SETTLE:g} s), or 0 to skip the realtime runs')
    speeds = {k: [] for k in TRANSPORTS}
    ages = {k: [] for k in TRANSPORTS}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for name, shm in TRANSPORTS.items():
                speeds[name].append(lockstep_speed(args.lockstep_seconds, Path(tmp) / f'l{i}{shm}', shm))
                if args.realtime_seconds > 0:
                    ages[name].append(realtime_figures(args.realtime_seconds, Path(tmp) / f'r{i}{shm}', shm))
    for name in TRANSPORTS:
        print(f'{name:>14}: lockstep with recorder median {statistics.median(speeds[name]):.2f}x real time '
              f'({", ".join(f"{v:.2f}" for v in speeds[name])})'
              + (f'; realtime encoder-to-command age p99 median {1e3 * statistics.median(a for a, _ in ages[name]):.2f} ms, '
                 f'samples timed out median {100 * statistics.median(f for _, f in ages[name]):.2f} %'
                 if ages[name] else ''))
    ratio = statistics.median(speeds['udp']) / statistics.median(speeds['shared memory'])
    print(f'lockstep speed, udp / shared memory: {ratio:.2f}')
    return 0


if __name__ == '__main__':
    try:
        sys.exit(main())
    except RuntimeError as e:
        sys.exit(f'bench_transport: {e}')
