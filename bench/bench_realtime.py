"""Benchmark of the realtime graph: real-time scheduling on and off, on a quiet and a loaded machine.

Each repeat runs the realtime graph (1 kHz plant, 500 Hz PD, recorder) once per condition, the
conditions alternated so that every one sees the same hour of the machine:
  normal   thread_priority 0, lock_memory false, cpu_latency_us -1: the nodes scheduled like any
           process (what flexcart did before);
  fifo     SCHED_FIFO 50 for every thread of the plant and of the controller, memory locked, but
           no CPU wake-up latency request;
  rt       the defaults: fifo plus a PM QoS request of 0 us on /dev/cpu_dma_latency while the
           nodes run (flexcart_runtime.realtime);
each quiet and with two busy-loop processes (`while True: pass`, one per core, normal priority)
loading both cores for the whole run. From each bag (the first 2 s skipped): the achieved rates
and their error against the nominal 1000 / 500 Hz, period jitter p99, the encoder-to-command age
p50/p99/max (MotorCommand stamp minus the stamp of the sample it used), samples lost, and the
deadline misses the nodes published on `diagnostics` (their totals), and the run's start-up
(run_graph's call to the plant's first sample) and shutdown (its last sample to every process
gone). Medians over the repeats, and the ratio of each condition to `normal, quiet` measured in
the same run.

    python bench/bench_realtime.py [--seconds 60] [--repeats 3] [--conditions normal fifo rt] [--no-load]
"""
import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))

from flexcart_tools.analysis import deadline_report  # noqa: E402
from flexcart_tools.graph.launcher import run_graph  # noqa: E402
from realtime_run import SKIP, busy_loops, realtime_figures, stop_busy_loops  # noqa: E402

KP, KD, STEP = 40.0, 1.8, 0.01
SCHEDULING = {'normal': {'thread_priority': 0, 'lock_memory': False, 'cpu_latency_us': -1},
              'fifo': {'cpu_latency_us': -1}, 'rt': {}}


def figures(bag: Path) -> dict:
    d, f = realtime_figures(bag, SKIP)
    ages = f['ages']
    out = {
        'encoder rate error (%)': 100 * (f['encoder rate'] / 1000.0 - 1),
        'motor_command rate error (%)': 100 * (f['command rate'] / 500.0 - 1),
        'encoder jitter p99 (ms)': f['encoder jitter p99'],
        'command jitter p99 (ms)': f['command jitter p99'],
        'age p50 (ms)': 1e3 * np.percentile(ages, 50),
        'age p99 (ms)': 1e3 * np.percentile(ages, 99),
        'age max (ms)': 1e3 * ages.max(),
        'encoder samples lost': f['encoder samples lost'],
    }
    for node, entry in deadline_report(d).items():
        short = node.replace('flexcart_', '').replace('pd_', '')
        for key, value in entry.items():
            if isinstance(value, int) and key not in ('reports', 'warnings', 't'):
                out[f'{short}: {key.replace("_", " ")}'] = float(value)
    return out


def one_run(seconds: float, bag: Path, scheduling: str, loaded: bool) -> dict:
    hogs = busy_loops(2) if loaded else []
    try:
        args = SCHEDULING[scheduling]
        r = run_graph(KP, KD, STEP, seconds, mode='realtime', bag=bag, progress=False,
                      plant_args=args, controller_args=args)
    finally:
        stop_busy_loops(hogs)
    if not r.ok:
        raise SystemExit(f'run failed: {r.failed}: {r.message}')
    out = figures(bag)
    # Item 5's start-up holds for realtime too: run_graph's call to the plant's first sample.
    out['start-up (s)'] = r.startup_time
    out['shutdown (s)'] = r.shutdown_time
    out['load average (1 min)'] = os.getloadavg()[0]
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--seconds', type=float, default=60.0)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--conditions', nargs='+', default=['normal', 'rt'], choices=sorted(SCHEDULING))
    ap.add_argument('--no-load', action='store_true', help='quiet runs only')
    args = ap.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    loads = [False] if args.no_load else [False, True]
    conditions = [(s, ld) for ld in loads for s in args.conditions]
    runs = {c: [] for c in conditions}
    with tempfile.TemporaryDirectory(prefix='bench-realtime-') as tmp:
        for i in range(args.repeats):
            for sched, loaded in conditions:
                bag = Path(tmp) / f'{sched}-{int(loaded)}-{i}'
                f = one_run(args.seconds, bag, sched, loaded)
                runs[(sched, loaded)].append(f)
                print(f'run {i + 1} {sched}{" loaded" if loaded else ""}: '
                      + ', '.join(f'{k} {v:.3g}' for k, v in f.items()), flush=True)
    names = [f'{s}{", 2 busy loops" if ld else ", quiet"}' for s, ld in conditions]
    keys = list(dict.fromkeys(k for c in conditions for f in runs[c] for k in f))
    print(f'\nrealtime graph, {args.seconds:g} s x {args.repeats} (median); normal = SCHED_OTHER, memory '
          'not locked; fifo = SCHED_FIFO 50, memory locked; rt = fifo + CPU wake-up latency 0 us (the default)')
    print('  ' + 'figure'.ljust(34) + ''.join(n.rjust(24) for n in names))
    for k in keys:
        vals = [statistics.median(f[k] for f in runs[c] if k in f) if any(k in f for f in runs[c])
                else float('nan') for c in conditions]
        print('  ' + k.ljust(34) + ''.join(f'{v:24.3f}' for v in vals))
    base = conditions[0]
    for k in ('age p99 (ms)', 'command jitter p99 (ms)'):
        b = statistics.median(f[k] for f in runs[base])
        ratios = ', '.join(f'{n} {statistics.median(f[k] for f in runs[c]) / b:.2f}'
                           for n, c in zip(names, conditions))
        print(f'  {k} as a ratio to {names[0]}: {ratios}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
