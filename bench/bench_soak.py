"""Soak benchmark of the node graph: realtime, 1 kHz plant / 500 Hz controller, with the recorder.

Reports, for a run of `--seconds` (default 600 s = 10 minutes; issue 5 target: zero lost, flat
memory):
  * lost messages per topic on the recorder side: encoder and plant_state carry the plant's
    sample index, so a gap in it is a lost message. MotorCommand carries no sequence number of
    its own (its .sample is the encoder sample it answers), so for motor_command the figure is
    controller ticks missing from the 2 ms stamp grid (a lost message or a timer tick the
    executor skipped; the two cannot be told apart from the bag);
  * the plant samples at 0 V because the last command was older than command_timeout;
  * achieved rates and period jitter (bench_graph._period_stats);
  * encoder-to-command latency: MotorCommand stamp minus the stamp of the encoder sample it
    answers (as bench_graph measures it), p50 / p99 / worst;
  * memory of every process (plant, controller, recorder): RSS sampled with psutil every
    `--rss-period` s; first-minute vs last-minute average and a least-squares slope (MiB/min),
    after the first 10 s of each process (start-up). For runs shorter than 3 minutes the windows
    are the first and last fifth of the rest.

    python bench/bench_soak.py [--seconds 600] [--rss-period 5] [--keep-bag DIR]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_graph import KD, KP, STEP, _period_stats  # noqa: E402
from flexcart_tools.bags import load_run  # noqa: E402
from flexcart_tools.graph.launcher import run_graph  # noqa: E402

MIB = 1024.0 * 1024.0
START_UP = 10.0              # s of RSS samples per process left out of the growth figures
WARMUP = 2.0                 # s of plant time skipped for rates/latency (discovery, start-up)
PLANT_PERIOD, CONTROLLER_PERIOD = 1e-3, 2e-3
# Substrings of a child's command line that say which node it is (the installed executables are
# Python scripts, so the executable itself is the interpreter).
NODE_MARKERS = {'plant': 'plant_node', 'controller': 'pd_controller', 'recorder': 'flexcart_recorder.recorder'}


def node_processes() -> dict:
    """node name -> psutil.Process among the children of this process (the launcher's nodes)."""
    import psutil
    found = {}
    for child in psutil.Process().children(recursive=True):
        try:
            cmdline = ' '.join(child.cmdline())
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
        for name, marker in NODE_MARKERS.items():
            if marker in cmdline and name not in found:
                found[name] = child
    return found


class RssSampler:
    """Samples the RSS of the launcher's node processes every `period` s in a thread.

    samples: node -> list of (monotonic s, RSS bytes). A process is re-found every period, so a
    node that appears late (the plant starts after the recorder is ready) is picked up.
    """

    def __init__(self, period: float = 5.0):
        self.period = period
        self.samples: dict[str, list] = {name: [] for name in NODE_MARKERS}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=10.0)

    def _run(self) -> None:
        import psutil
        while not self._stop.is_set():
            now = time.monotonic()
            for name, proc in node_processes().items():
                try:
                    self.samples[name].append((now, proc.memory_info().rss))
                except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                    pass
            self._stop.wait(self.period)


def memory_growth(samples: list, window: float = 60.0, skip: float = START_UP) -> dict:
    """Memory figures (MiB) of one process from (t s, RSS bytes) samples.

    The first `skip` s after the process was first seen are start-up (imports, DDS discovery,
    the 1000-deep publisher histories filling) and left out. first/last: mean RSS over the first
    and last `window` s of the rest (a fifth of its span if that is shorter than 3 windows);
    growth = last - first; slope: least-squares MiB/min over everything after `skip`; peak (all).
    """
    peak = max((s[1] for s in samples), default=float('nan')) / MIB
    if samples:
        t_first = samples[0][0]
        samples = [s for s in samples if s[0] >= t_first + skip]
    if len(samples) < 2:
        return {'n': len(samples), 'first': float('nan'), 'last': float('nan'), 'growth': float('nan'),
                'slope': float('nan'), 'peak': peak, 'span': 0.0}
    t = np.array([s[0] for s in samples], dtype=float)
    t -= t[0]
    rss = np.array([s[1] for s in samples], dtype=float) / MIB
    span = t[-1]
    w = window if span >= 3 * window else span / 5.0
    first = rss[t <= w].mean()
    last = rss[t >= span - w].mean()
    slope = float(np.polyfit(t / 60.0, rss, 1)[0]) if span > 0 else float('nan')
    return {'n': len(samples), 'first': float(first), 'last': float(last), 'growth': float(last - first),
            'slope': slope, 'peak': float(peak), 'span': float(span)}


def command_ages(encoder: dict, command: dict, t_min: float = WARMUP) -> np.ndarray:
    """Encoder-to-command age (s) of every command after t_min and up to the plant's last sample.

    MotorCommand stamp minus the stamp of the encoder sample it answers (the bench_graph measure:
    transport latency plus the wait for the 500 Hz timer).
    """
    mask = (command['t'] > t_min) & (command['t'] <= encoder['t'][-1])
    order = np.argsort(encoder['sample'])
    samples = encoder['sample'][order]
    pos = np.searchsorted(samples, command['sample'][mask])
    pos = np.clip(pos, 0, samples.size - 1)
    found = samples[pos] == command['sample'][mask]
    return (command['t'][mask][found] - encoder['t'][order][pos[found]])


def lost_samples(sample: np.ndarray) -> tuple[int, int]:
    """(missing, expected) sample indices between the first and the last one recorded."""
    if sample.size == 0:
        return 0, 0
    expected = int(sample[-1] - sample[0] + 1)
    return expected - int(np.unique(sample).size), expected


def missing_ticks(stamps: np.ndarray, period: float) -> int:
    """Controller ticks missing from a periodic stamp sequence: gaps of n periods count n - 1."""
    if stamps.size < 2:
        return 0
    gaps = np.round(np.diff(np.sort(stamps)) / period).astype(np.int64)
    return int(np.sum(np.clip(gaps - 1, 0, None)))


def soak_figures(bag: Path, rss: dict, run=None) -> dict:
    """Every soak figure from a recorded realtime bag and the RSS samples (see module doc)."""
    d = load_run(bag)
    enc, st, cmd = d.encoder, d.state, d.command
    lost_enc, exp_enc = lost_samples(enc['sample'])
    lost_st, exp_st = lost_samples(st['sample'])
    c_mask = (cmd['t'] > WARMUP) & (cmd['t'] <= enc['t'][-1])
    ages = command_ages(enc, cmd)
    e_mask = enc['t'] > WARMUP
    out = {
        'plant_seconds': float(enc['t'][-1]),
        'lost': {'encoder': [lost_enc, exp_enc], 'plant_state': [lost_st, exp_st],
                 'motor_command_missing_ticks': [missing_ticks(cmd['t'][c_mask], CONTROLLER_PERIOD),
                                                 int(np.count_nonzero(c_mask))]},
        'timed_out_after_1s': int(np.count_nonzero(st['timed_out'][st['t'] > 1.0])),
        'encoder_rate_hz': float(1.0 / np.mean(np.diff(enc['t'][e_mask]))),
        'command_rate_hz': float(1.0 / np.mean(np.diff(cmd['t'][c_mask]))),
        'encoder_stats': _period_stats(enc['t'][e_mask], PLANT_PERIOD),
        'command_stats': _period_stats(cmd['t'][c_mask], CONTROLLER_PERIOD),
        'age_ms': {'p50': 1e3 * float(np.percentile(ages, 50)), 'p99': 1e3 * float(np.percentile(ages, 99)),
                   'max': 1e3 * float(ages.max()), 'n': int(ages.size)},
        'memory_mib': {name: memory_growth(s) for name, s in rss.items()},
        'bag_complete': bool(d.complete),
        'bag_problems': list(d.problems),
    }
    if run is not None:
        out['wall_time'] = run.wall_time
        out['cpu_percent'] = {k: 100.0 * v / run.wall_time for k, v in run.cpu_seconds.items()}
    return out


def run_soak(seconds: float, bag: Path, rss_period: float = 5.0, **run_kwargs):
    """Realtime run with the recorder while sampling RSS; (RunResult, rss samples)."""
    with RssSampler(rss_period) as sampler:
        result = run_graph(KP, KD, STEP, seconds, mode='realtime', bag=bag, progress=False, **run_kwargs)
    return result, sampler.samples


def print_figures(f: dict) -> None:
    print(f'  {f["plant_seconds"]:.1f} s of plant samples' + (f' in {f["wall_time"]:.1f} s wall' if 'wall_time' in f else ''))
    for name in ('encoder', 'plant_state'):
        lost, expected = f['lost'][name]
        print(f'  lost {name}: {lost} of {expected} (sample-index gaps in the bag)')
    miss, n = f['lost']['motor_command_missing_ticks']
    print(f'  motor_command: {miss} ticks missing from the 2 ms stamp grid ({n} recorded after {WARMUP:g} s)')
    print(f'  plant samples at 0 V for command timeout after the first second: {f["timed_out_after_1s"]}')
    print(f'  encoder:       {f["encoder_stats"]}')
    print(f'  motor_command: {f["command_stats"]}')
    a = f['age_ms']
    print(f'  encoder-to-command age: p50 {a["p50"]:.3f} ms, p99 {a["p99"]:.3f} ms, worst {a["max"]:.3f} ms '
          f'({a["n"]} commands)')
    for name, m in f['memory_mib'].items():
        print(f'  RSS {name:10s}: first {m["first"]:7.1f} MiB, last {m["last"]:7.1f} MiB, growth '
              f'{m["growth"]:+6.2f} MiB, slope {m["slope"]:+.3f} MiB/min, peak {m["peak"]:.1f} MiB '
              f'({m["n"]} samples over {m["span"]:.0f} s)')
    if 'cpu_percent' in f:
        print('  CPU per process (of one core): '
              + ', '.join(f'{k} {v:.0f} %' for k, v in f['cpu_percent'].items()))
    print(f'  bag complete: {f["bag_complete"]}, problems: {f["bag_problems"] or "none"}')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seconds', type=float, default=600.0, help='realtime run length (s)')
    ap.add_argument('--rss-period', type=float, default=5.0, help='s between RSS samples')
    ap.add_argument('--keep-bag', type=Path, default=None, help='directory for the bag (default: a temp dir)')
    ap.add_argument('--json', type=Path, default=None, help='also write the figures to this JSON file')
    args = ap.parse_args()
    if not args.seconds > 0 or not args.rss_period > 0:
        print('bench_soak: error: --seconds and --rss-period must be > 0', file=sys.stderr)
        return 2
    base = args.keep_bag if args.keep_bag else Path(tempfile.mkdtemp(prefix='flexcart-soak-'))
    base.mkdir(parents=True, exist_ok=True)
    bag = base / 'soak'
    print(f'soak: realtime 1 kHz plant / 500 Hz controller + recorder, {args.seconds:g} s, bag {bag}', flush=True)
    result, rss = run_soak(args.seconds, bag, args.rss_period)
    if not result.ok:
        print(f'  run failed: {result.failed}: {result.message} (logs in {result.log_dir})')
        return 1
    figures = soak_figures(bag, rss, result)
    print_figures(figures)
    if args.json:
        figures['rss_samples'] = {k: [[t, b] for t, b in v] for k, v in rss.items()}
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
