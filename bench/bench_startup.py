"""Start-up of the node executables: wall time from exec to the node's "up" log line (the node
created, its publishers and subscriptions made), median of --repeats starts each.

With --baseline ROOT (another flexcart checkout, set up), the same is measured there,
interleaved start by start in this run, and the ratio is printed: the machine's speed drifts by
1.5x within an hour, so only figures taken side by side compare. With --bootstrap, this checkout
is also started with the environment the launcher gives its nodes (rosenv.child_environment:
the ROS wheels' library path and guard set, so the interpreter does not re-exec itself), beside
the plain `flexcart env` start; CPU seconds of the start (user + system, to the "up" line and
the process's end, which load moves less than wall time) are printed too.

    python bench/bench_startup.py [--repeats 7] [--baseline /path/to/other/checkout] [--bootstrap]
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
    return start_up_cpu(root, env, node)[0]


def start_up_cpu(root: Path, env: dict, node: str) -> tuple[float, float]:
    """(wall s exec -> "up", CPU s of the process from exec to its exit right after "up")."""
    exe, marker = NODES[node]
    t0 = time.perf_counter()
    proc = subprocess.Popen([str(root / 'ros2_ws' / 'install' / exe), '--ros-args', '-p', 'mode:=realtime',
                             '-p', 'wait_subscribers:=1'], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    seen = []
    wall = None
    try:
        for line in proc.stdout:
            if marker in line:
                wall = time.perf_counter() - t0
                break
            seen.append(line)
        else:
            raise RuntimeError(f'{root}: {node} exited before "{marker}":\n' + ''.join(seen[-10:]))
    finally:
        proc.terminate()
        proc.stdout.close()
        _, _, usage = os.wait4(proc.pid, 0)
        proc.returncode = 0
    return wall, usage.ru_utime + usage.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--repeats', type=int, default=7)
    ap.add_argument('--baseline', type=Path, help='another flexcart checkout to measure beside this one')
    ap.add_argument('--bootstrap', action='store_true',
                    help="also start this checkout's nodes without the ROS wheels' re-exec (as the launcher does)")
    args = ap.parse_args()
    roots = {'this': ROOT} | ({'baseline': args.baseline.resolve()} if args.baseline else {})
    envs = {k: environment(r) for k, r in roots.items()}
    if args.bootstrap:
        sys.path.insert(0, str(ROOT / 'tools'))
        from flexcart_tools.graph.rosenv import BOOTSTRAP_GUARD, bootstrapped_ld_path
        skip = dict(envs['this'])
        skip['LD_LIBRARY_PATH'] = bootstrapped_ld_path(skip.get('LD_LIBRARY_PATH'))
        skip[BOOTSTRAP_GUARD] = '1'
        roots['this, no re-exec'] = ROOT
        envs['this, no re-exec'] = skip
    times = {(k, n): [] for k in roots for n in NODES}
    cpu = {(k, n): [] for k in roots for n in NODES}
    for _ in range(args.repeats):
        for node in NODES:
            for k, r in roots.items():
                wall, used = start_up_cpu(r, envs[k], node)
                times[(k, node)].append(wall)
                cpu[(k, node)].append(used)
    for node in NODES:
        line = f'{node:>10}: exec -> "{NODES[node][1]}" median ' + ', '.join(
            f'{k} {statistics.median(times[(k, node)]):.3f} s' for k in roots)
        if args.baseline:
            line += f'  (this / baseline = {statistics.median(times[("this", node)]) / statistics.median(times[("baseline", node)]):.2f})'
        print(line)
        print(f'{"":>10}  CPU of the start, median ' + ', '.join(
            f'{k} {statistics.median(cpu[(k, node)]):.3f} s' for k in roots))
    print('load average ' + ' '.join(Path('/proc/loadavg').read_text().split()[:3]))
    return 0


if __name__ == '__main__':
    sys.exit(main())
