"""Benchmark: the Monte Carlo and the fine scan, serial vs a local Dask cluster (issue 15).

Run (in the flexcart environment, preferably on a quiet machine):
    cd /work/main && eval "$(tools/flexcart env)" && python bench/bench_robust.py
    python bench/bench_robust.py --samples 1000      # the full 1000 x 401 x 201 (~10 min serial)

(A) --samples parameter samples x the full default grid 401 x 201 (the design's reduced path:
    counts per gain pair), serial (tasks in this process) vs --workers N worker processes.
(B) a 1268 x 636 scan of the seed plant, serial vs --workers N.
Both: the same tasks in both runs (bit-identical results, checked), wall-clock seconds, median
of --repeats runs (serial and distributed alternated, so both see the same drift of the load), speed-up = serial / distributed, efficiency = speed-up / N, the cluster's
start-up time apart, peak RSS of every worker, and the peak traced memory of one task.
CPU (the machine is shared, so wall ratios are partly the load): the CPU seconds of the serial
process, of each worker and of the client process (which for a local cluster also runs the
scheduler and the nannies); speed-up from CPU = serial CPU / (all CPU of the distributed run / N),
what N dedicated cores would give with perfect balance, and serial CPU / busiest worker CPU.
--profile: one more distributed run of each under cProfile on the client side (main thread and
event-loop thread, by thread CPU time).
(C) a paper projection to 64 workers from the measured per-task cost c (serial wall / tasks)
    and the measured per-task overhead o (N * distributed wall - serial wall) / tasks:
    T(64) = ceil(tasks / 64) * (c + o) + fixed, fixed = the round trip of one empty task.
    This assumes 64 dedicated cores, the scheduler keeping up (about 1 ms of scheduler time per
    task, i.e. <= 1000 tasks/s), and the measured c; it is arithmetic, not a measurement.
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT / 'tools', ROOT / 'ros2_ws' / 'src' / 'flexcart_plant'):
    sys.path.insert(0, str(p))

from flexcart_core import model  # noqa: E402
from flexcart_core.params import load_params  # noqa: E402
from flexcart_core import cluster  # noqa: E402
from flexcart_core.robust import robust_block, robust_shares, sample_plants  # noqa: E402
from flexcart_core.scan import scan_gain_plane  # noqa: E402


def _peak_rss_mb() -> float:
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _noop(x):
    return x


def _warm(_):
    """Import the core and run one tiny task (a worker's first task pays its imports)."""
    from flexcart_core.scan import scan_block
    scan_block(np.array(model.SEED_G1_NUM, float), np.array(model.SEED_G1_DEN, float),
               np.array([40.0, 10.0]), np.array([1.8, 0.5]), 0.005, 'filtered-derivative')
    return os.getpid()


def worst_task_memory_mb(params) -> float:
    """Peak traced memory of one full task in the stable region (every loop marched: the most)."""
    num = np.tile(np.array(model.SEED_G1_NUM, float), (4, 1))
    den = np.tile(np.array(model.SEED_G1_DEN, float), (4, 1))
    kp, kd = np.linspace(5, 60, 100), np.linspace(-3, 10, 50)
    KP, KD = [g.ravel() for g in np.meshgrid(kp, kd, indexing='ij')]
    tracemalloc.start()
    out = robust_block(num, den, KP, KD, 0.005, 'filtered-derivative', True)
    peak = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    return peak, float(out['stable'].mean() / 4)


def _cpu():
    return time.process_time()


def timed(fn, repeats: int, client=None):
    """(median wall, walls, last result, median CPU s of this process, median CPU s per worker)."""
    walls, cpus, wcpus, out = [], [], [], None
    for _ in range(repeats):
        w0 = client.run(_cpu) if client is not None else {}
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        w1 = client.run(_cpu) if client is not None else {}
        wcpus.append([w1[k] - w0[k] for k in w1 if k in w0])
    per_worker = [statistics.median(x) for x in zip(*wcpus)] if wcpus and wcpus[0] else []
    return statistics.median(walls), walls, out, statistics.median(cpus), per_worker


def interleaved(serial_fn, dist_fn, repeats: int, client):
    """Serial and distributed runs alternated (the machine's load drifts: both see the same)."""
    runs = [(timed(serial_fn, 1), timed(dist_fn, 1, client)) for _ in range(repeats)]

    def merge(items):
        return (statistics.median(i[0] for i in items), [i[0] for i in items], items[-1][2],
                statistics.median(i[3] for i in items),
                [statistics.median(x) for x in zip(*[i[4] for i in items])] if items[0][4] else [])
    return merge([r[0] for r in runs]), merge([r[1] for r in runs])


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def report(name, tasks, serial, dist, workers, worker_rss, task_peak_mb, identical):
    speedup = serial[0] / dist[0]
    busiest = serial[3] / max(dist[4]) if dist[4] else math.nan
    total = sum(dist[4]) + dist[3]                  # all the CPU of the distributed run
    on_cores = serial[3] / (total / workers) if total > 0 else math.nan
    c = serial[0] / tasks
    o = max(0.0, (workers * dist[0] - serial[0]) / tasks)
    o_cpu = (total - serial[3]) / tasks
    print(f'{name}: {tasks} tasks (load average now {_load()})')
    print(f'  serial      median {serial[0]:8.2f} s  (runs: {", ".join(f"{w:.2f}" for w in serial[1])})')
    print(f'  {workers} workers   median {dist[0]:8.2f} s  (runs: {", ".join(f"{w:.2f}" for w in dist[1])})')
    print(f'  speed-up (wall) {speedup:.2f}x, efficiency {100 * speedup / workers:.0f} % '
          f'(target >= 1.8x on 2 cores: {"met" if speedup >= 1.8 else "NOT met"}); bit-identical: {identical}')
    print(f'  CPU: serial {serial[3]:.2f} s (wall/CPU {serial[0] / serial[3]:.2f}: the share of a core this process got); '
          f'workers ' + ', '.join(f'{c:.2f} s' for c in dist[4]) + f', client {dist[3]:.2f} s; '
          f'all {total:.2f} s = {100 * total / serial[3]:.0f} % of serial')
    print(f'  speed-up from CPU: serial CPU / (all CPU of the run / {workers} cores) {on_cores:.2f}x '
          f'(what {workers} dedicated cores would give with perfect balance); serial CPU / busiest worker CPU '
          f'{busiest:.2f}x (ignores the client, and on a loaded machine the worker that gets more CPU takes more tasks)')
    print(f'  per task: cost c = {1e3 * c:.1f} ms wall ({1e3 * serial[3] / tasks:.1f} ms CPU), overhead o = '
          f'{1e3 * o:.1f} ms wall, {1e3 * o_cpu:.1f} ms CPU (workers + client beyond serial); '
          f'peak traced memory of one task {task_peak_mb:.1f} MB; worker peak RSS '
          + ', '.join(f'{r:.0f} MB' for r in worker_rss))
    return c, o, speedup


def _load() -> str:
    return ', '.join(f'{x:.1f}' for x in os.getloadavg())


def profile_client(fn, client, label, top=10):
    """cProfile of one distributed run on the client side: the main thread and the event-loop
    thread (distributed's client, and for a local cluster its scheduler and nannies, run there),
    both timed by the thread's CPU time (not wall: the machine is shared)."""
    import cProfile
    import io
    import pstats
    import threading
    main, loop = cProfile.Profile(time.thread_time), cProfile.Profile(time.thread_time)
    done = threading.Event()

    def switch(on):
        loop.enable() if on else loop.disable()
        done.set()
    client.loop.add_callback(switch, True)
    done.wait()
    done.clear()
    main.enable()
    try:
        fn()
    finally:
        main.disable()
        client.loop.add_callback(switch, False)
        done.wait()
    for name, prof in (('main thread', main), ('event-loop thread', loop)):
        buf = io.StringIO()
        stats = pstats.Stats(prof, stream=buf)
        stats.sort_stats('tottime').print_stats(top)
        print(f'  client profile, {label}, {name}: {stats.total_tt:.2f} s thread CPU; top {top} by own time:')
        rows = buf.getvalue().splitlines()
        head = next((i for i, r in enumerate(rows) if r.strip().startswith('ncalls')), None)
        for r in rows[head:] if head is not None else []:
            if r.strip():
                print('    ' + r.replace(str(ROOT) + '/', '').replace(sys.prefix + '/lib/', '')[:150])


def project(name, tasks_full, c, o, fixed, workers=64):
    t1 = tasks_full * c
    tn = math.ceil(tasks_full / workers) * (c + o) + fixed
    sched = tasks_full * 1e-3        # the scheduler's ~1 ms per task, spread over the run
    tn = max(tn, sched)
    print(f'  projection ({name}, {tasks_full} tasks): 1 core {t1:.0f} s; {workers} workers '
          f'~{tn:.1f} s (speed-up ~{t1 / tn:.0f}x, efficiency ~{100 * t1 / tn / workers:.0f} %)')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--samples', type=int, default=16, help='Monte Carlo samples for (A) (default 16; the issue: 1000)')
    ap.add_argument('--workers', type=int, default=2)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--skip-mc', action='store_true')
    ap.add_argument('--skip-scan', action='store_true')
    ap.add_argument('--profile', action='store_true',
                    help='one more distributed run of each, under cProfile on the client side (thread CPU)')
    args = ap.parse_args()
    print(f'machine: {os.cpu_count()} CPUs, load average {", ".join(f"{x:.1f}" for x in os.getloadavg())} '
          f'(other processes share the cores: the figures are what this run got)')
    print(f'task size: <= {cluster.TASK_ROWS} loops; {args.repeats} runs each, median')

    params = load_params()
    kp = np.linspace(-200, 200, 401)
    kd = np.linspace(-10, 10, 201)
    KP, KD = [g.ravel() for g in np.meshgrid(kp, kd, indexing='ij')]

    t0 = time.perf_counter()
    backend = cluster.DaskBackend.local(args.workers)
    startup = time.perf_counter() - t0
    print(f'local cluster of {args.workers} workers (127.0.0.1) started in {startup:.1f} s (not in the figures)')
    serial_backend = cluster.SerialBackend()
    try:
        backend.map(_warm, [(i,) for i in range(4 * args.workers)])
        fixed = timed(lambda: backend.map(_noop, [(0,)]), 5)[0]
        heavy, share = worst_task_memory_mb(params)
        print(f'peak traced memory of one {cluster.TASK_ROWS}-loop task in the stable region ({100 * share:.0f} % '
              f'stable, marched): {heavy:.1f} MB ({1e3 * heavy / cluster.TASK_ROWS:.2f} kB per loop)')
        print(f'round trip of one empty task: {1e3 * fixed:.1f} ms (the fixed cost in the projection)')
        if not args.skip_mc:
            plants = sample_plants(params, args.samples, seed=args.seed)
            tiles = cluster.tile(plants.count, KP.size, cluster.TASK_ROWS)
            # One task's memory, traced (numpy reports its buffers to tracemalloc).
            (s0, s1), g = tiles[len(tiles) // 2]
            tracemalloc.start()
            robust_block(plants.num[s0:s1], plants.den[s0:s1], KP[g], KD[g], 0.005, 'filtered-derivative',
                         True)
            task_peak = tracemalloc.get_traced_memory()[1] / 2 ** 20
            tracemalloc.stop()
            serial, dist = interleaved(lambda: robust_shares(plants, KP, KD, backend=serial_backend),
                                       lambda: robust_shares(plants, KP, KD, backend=backend), args.repeats,
                                       backend.client)
            identical = all(same(serial[2][k], dist[2][k]) for k in ('stable', 'settling', 'overshoot', 'sse', 'all'))
            rss = sorted(backend.client.run(_peak_rss_mb).values())
            rows = plants.count * KP.size
            print(f'(A) Monte Carlo: {plants.count} samples x {KP.size} grid points = {rows} loops '
                  f'({1e6 * serial[0] / rows:.2f} us per loop serial)')
            c, o, _ = report('(A)', len(tiles), serial, dist, args.workers, rss, task_peak, identical)
            full_tasks = len(cluster.tile(1000, KP.size, cluster.TASK_ROWS))
            print(f'  1000 samples x the full grid from the measured per-loop cost: serial ~{serial[0] * 1000 / plants.count:.0f} s, '
                  f'{args.workers} workers ~{dist[0] * 1000 / plants.count:.0f} s')
            project('(A) at 1000 samples', full_tasks, c, o, fixed)
            if args.profile:
                profile_client(lambda: robust_shares(plants, KP, KD, backend=backend), backend.client, '(A)')
        if not args.skip_scan:
            num, den = np.array(model.SEED_G1_NUM, float), np.array(model.SEED_G1_DEN, float)
            fkp, fkd = np.linspace(-200, 200, 1268), np.linspace(-10, 10, 636)
            n_tasks = cluster.scan_stride(fkp.size * fkd.size, cluster.TASK_ROWS)
            tracemalloc.start()
            part = cluster.scan_task(num, den, fkp, fkd, n_tasks // 2, n_tasks, 0.005, 'filtered-derivative')
            task_peak = tracemalloc.get_traced_memory()[1] / 2 ** 20
            tracemalloc.stop()
            sent = part['code'].nbytes + part['data'].nbytes
            serial, dist = interleaved(lambda: scan_gain_plane(num, den, fkp, fkd, backend=serial_backend),
                                       lambda: scan_gain_plane(num, den, fkp, fkd, backend=backend), args.repeats,
                                       backend.client)
            identical = all(same(getattr(serial[2], k), getattr(dist[2], k))
                            for k in ('stable', 'settling_time', 'overshoot', 'damping_ratio', 'sse', 'feasible',
                                      'poles'))
            rss = sorted(backend.client.run(_peak_rss_mb).values())
            points = fkp.size * fkd.size
            print(f'(B) scan 1268 x 636 = {points} points (seed plant); one task sends back {sent / 1e3:.0f} kB '
                  f'({sent * n_tasks / points:.1f} B per point; the full maps hold '
                  f'{sum(getattr(serial[2], k).nbytes for k in ("stable", "settling_time", "overshoot", "damping_ratio", "sse", "feasible", "poles")) / points:.0f} B per point)')
            c, o, _ = report('(B)', n_tasks, serial, dist, args.workers, rss, task_peak, identical)
            project('(B)', n_tasks, c, o, fixed)
            if args.profile:
                profile_client(lambda: scan_gain_plane(num, den, fkp, fkd, backend=backend), backend.client, '(B)')
    finally:
        backend.close()
    print(f'load average at the end: {_load()}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
