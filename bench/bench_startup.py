"""Start-up of the node executables: wall time from exec to the node's "up" log line (the node
created, its publishers and subscriptions made), median of --repeats starts each.

With --baseline ROOT (another flexcart checkout, set up), the same is measured there,
interleaved start by start in this run, and the ratio is printed: the machine's speed drifts by
1.5x within an hour, so only figures taken side by side compare.

    python bench/bench_startup.py [--repeats 7] [--baseline /path/to/other/checkout]
"""
import argparse
import os
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NODES = {'plant': ('flexcart_plant/lib/flexcart_plant/plant_node', 'plant up'),
         'controller': ('flexcart_controller/lib/flexcart_controller/pd_controller', 'PD up')}


def environment(root: Path) -> dict:
    """`flexcart env` of `root`, computed from a clean environment (not this checkout's paths)."""
    clean = {k: os.environ[k] for k in ('HOME', 'LANG', 'TMPDIR') if k in os.environ}
    clean['PATH'] = '/usr/local/bin:/usr/bin:/bin'
    out = subprocess.run([str(root / 'tools' / 'flexcart'), 'env'], capture_output=True, text=True, check=True,
                         env=clean).stdout
    env = dict(clean)
    for line in out.splitlines():
        if line.startswith('export '):
            k, _, v = line[len('export '):].partition('=')
            env[k] = shlex.split(v)[0] if v else ''
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(60 + os.getpid() % 20)
    return env


def start_up(root: Path, env: dict, node: str) -> float:
    exe, marker = NODES[node]
    t0 = time.perf_counter()
    proc = subprocess.Popen([str(root / 'ros2_ws' / 'install' / exe), '--ros-args', '-p', 'mode:=realtime',
                             '-p', 'wait_subscribers:=1'], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    seen = []
    try:
        for line in proc.stdout:
            if marker in line:
                return time.perf_counter() - t0
            seen.append(line)
        raise RuntimeError(f'{root}: {node} exited before "{marker}":\n' + ''.join(seen[-10:]))
    finally:
        proc.terminate()
        proc.wait(10)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--repeats', type=int, default=7)
    ap.add_argument('--baseline', type=Path, help='another flexcart checkout to measure beside this one')
    args = ap.parse_args()
    roots = {'this': ROOT} | ({'baseline': args.baseline.resolve()} if args.baseline else {})
    envs = {k: environment(r) for k, r in roots.items()}
    times = {(k, n): [] for k in roots for n in NODES}
    for _ in range(args.repeats):
        for node in NODES:
            for k, r in roots.items():
                times[(k, node)].append(start_up(r, envs[k], node))
    for node in NODES:
        line = f'{node:>10}: exec -> "{NODES[node][1]}" median ' + ', '.join(
            f'{k} {statistics.median(times[(k, node)]):.3f} s' for k in roots)
        if args.baseline:
            line += f'  (this / baseline = {statistics.median(times[("this", node)]) / statistics.median(times[("baseline", node)]):.2f})'
        print(line)
    return 0


if __name__ == '__main__':
    sys.exit(main())
