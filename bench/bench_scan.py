"""Benchmark: the batched gain-plane scan against the python-control per-point baseline.

Run (in the flexcart environment, preferably on a quiet machine):
    cd /work/main && eval "$(tools/flexcart env)" && nice python bench/bench_scan.py

Baseline = the seed's method in python-control: for each grid point build the loop with
control.feedback(C*G, 1), check stability from its poles, and call control.step_info when stable.
It is timed on a random sample of grid points in this process and extrapolated to the grid.
The batched scan is timed over the whole grid (best of --repeats). Times are CPU seconds of
this process (time.process_time), which a shared machine disturbs less than wall time.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT / 'tools', ROOT / 'ros2_ws' / 'src' / 'flexcart_plant'):
    sys.path.insert(0, str(p))

from flexcart_core import model  # noqa: E402
from flexcart_core.params import load_params  # noqa: E402
from flexcart_core.closedloop import closed_loop  # noqa: E402
from flexcart_core.pd import controller_coefficients  # noqa: E402
from flexcart_core.scan import STAGES, scan_gain_plane  # noqa: E402
from flexcart_core.stepinfo import lti_stepinfo  # noqa: E402

TAU = 0.005


def baseline_point(G, kp, kd):
    import control
    cn, cd = controller_coefficients(kp, kd, TAU)
    loop = control.feedback(control.tf(cn, cd) * G, 1)
    stable = bool(np.all(np.real(loop.poles()) < 0))
    info = None
    if stable:
        try:
            info = control.step_info(loop)
        except Exception:   # step_info fails on some responses: counts as a failed point
            info = None
    return stable, info


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--samples', type=int, default=200, help='baseline grid points timed (default 200)')
    ap.add_argument('--repeats', type=int, default=5, help='batched runs, best taken (default 5)')
    ap.add_argument('--no-10x', action='store_true', help='skip the real 10x-points run')
    ap.add_argument('--seed', type=int, default=1)
    args = ap.parse_args()
    warnings.simplefilter('ignore')
    import control

    num, den = model.g1_coefficients(load_params())
    G = control.tf(num, den)
    kp = np.linspace(-200, 200, 401)
    kd = np.linspace(-10, 10, 201)
    n_points = kp.size * kd.size

    # --- batched ---------------------------------------------------------------------------
    runs = []
    for _ in range(args.repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        result = scan_gain_plane(num, den, kp, kd, TAU)
        runs.append((time.process_time() - c0, time.perf_counter() - w0, result))
    best_cpu, best_wall, result = min(runs, key=lambda r: r[0])
    print(f'grid {kp.size} x {kd.size} = {n_points} points; stable {result.stable_count}, '
          f'feasible {result.feasible_count}, per-point fallbacks {result.fallback_count}')
    print(f'batched scan: best of {args.repeats}: {best_cpu:.3f} s CPU ({best_wall:.3f} s wall); '
          f'all runs CPU: {", ".join(f"{r[0]:.3f}" for r in runs)}')
    print('  stages (s, best run): ' + ', '.join(f'{k} {result.timings.get(k, 0.0):.3f}' for k in STAGES))

    # --- baseline on a random sample --------------------------------------------------------
    rng = np.random.default_rng(args.seed)
    flat = rng.choice(n_points, size=min(args.samples, n_points), replace=False)
    ii, jj = np.unravel_index(flat, (kp.size, kd.size))
    per_point = []
    infos = []
    c0 = time.process_time()
    for i, j in zip(ii, jj):
        t0 = time.process_time()
        stable, info = baseline_point(G, kp[i], kd[j])
        per_point.append(time.process_time() - t0)
        infos.append((i, j, stable, info))
    base_cpu = time.process_time() - c0
    per_point = np.array(per_point)
    stable_mask = np.array([s for _, _, s, _ in infos])
    extrap = per_point.mean() * n_points
    # Stratified by stability with the scan's exact counts (stable points cost ~15x more).
    strat = math.nan
    if stable_mask.any() and (~stable_mask).any():
        strat = (per_point[stable_mask].mean() * result.stable_count
                 + per_point[~stable_mask].mean() * (n_points - result.stable_count))
    failed = sum(1 for _, _, s, info in infos if s and info is None)
    print(f'baseline (python-control feedback + poles + step_info): {len(flat)} random points in {base_cpu:.2f} s CPU; '
          f'{per_point[stable_mask].mean() * 1e3 if stable_mask.any() else math.nan:.2f} ms per stable point, '
          f'{per_point[~stable_mask].mean() * 1e3 if (~stable_mask).any() else math.nan:.2f} ms per unstable point, '
          f'{failed} step_info failures')
    print(f'  extrapolated to {n_points} points: {extrap:.1f} s (plain mean), {strat:.1f} s (stratified by stability)')
    print(f'speed-up: {extrap / best_cpu:.0f}x (plain), {strat / best_cpu:.0f}x (stratified)')

    # --- accuracy: baseline vs exact, batched vs exact on the sampled stable points -----------
    d_base_ts = d_base_os = d_scan_ts = d_scan_os = 0.0
    n_cmp = 0
    for i, j, stable, info in infos:
        if not stable:
            continue
        loop = closed_loop(num, den, kp[i], kd[j], TAU, with_stepinfo=False)
        exact = lti_stepinfo(loop.num, loop.den)
        n_cmp += 1
        d_scan_ts = max(d_scan_ts, abs(result.settling_time[i, j] - exact['SettlingTime']))
        d_scan_os = max(d_scan_os, abs(result.overshoot[i, j] - exact['Overshoot']))
        if info is not None:
            if math.isfinite(info['SettlingTime']):
                d_base_ts = max(d_base_ts, abs(info['SettlingTime'] - exact['SettlingTime']))
            d_base_os = max(d_base_os, abs(info['Overshoot'] - exact['Overshoot']))
    print(f'accuracy on {n_cmp} sampled stable points vs exact lti_stepinfo: '
          f'baseline max |dTs| {d_base_ts:.3g} s, |dOS| {d_base_os:.3g} pp; '
          f'batched max |dTs| {d_scan_ts:.3g} s, |dOS| {d_scan_os:.3g} pp')

    # --- scaling ----------------------------------------------------------------------------
    if not args.no_10x:
        kp10 = np.linspace(-200, 200, 1268)
        kd10 = np.linspace(-10, 10, 636)
        c0 = time.process_time()
        r10 = scan_gain_plane(num, den, kp10, kd10, TAU)
        cpu10 = time.process_time() - c0
        print(f'10x points ({kp10.size} x {kd10.size} = {kp10.size * kd10.size}): {cpu10:.3f} s CPU '
              f'({cpu10 / best_cpu:.1f}x the time), stable {r10.stable_count}')
        print(f'100x points (~{100 * n_points}): extrapolated linearly from the 10x run: {10 * cpu10:.1f} s CPU '
              f'(memory ~{100 * n_points * 6 * 16 * 4 / 1e9:.1f} GB of complex work arrays if done in one batch: '
              'chunk it)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
