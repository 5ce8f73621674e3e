"""Benchmark: Monte Carlo robustness on the batched core, 1000 samples x the default gain grid.

Run (in the flexcart environment, preferably on a quiet machine):
    cd /work/main && eval "$(tools/flexcart env)" && nice python bench/bench_robust.py

1000 samples x 80,601 grid points is 80.6 million closed loops. This script times, for real,
(a) --samples samples x a random subset of the grid and (b) a few samples x the whole grid,
and extrapolates each linearly (the core is linear in rows; the mix of stable and unstable rows
matters, which (b) has exactly) to 1000 x 80,601. CPU seconds of this process.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT / 'tools', ROOT / 'ros2_ws' / 'src' / 'flexcart_plant'):
    sys.path.insert(0, str(p))

from flexcart_plant.params import load_params  # noqa: E402
from flexcart_tools.robust import evaluate_gains, sample_plants, spec_fractions  # noqa: E402
from flexcart_tools.scan import STAGES  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--samples', type=int, default=1000)
    ap.add_argument('--subset', type=int, default=400, help='grid points for run (a) (default 400)')
    ap.add_argument('--full-grid-samples', type=int, default=10, help='samples for run (b) (default 10)')
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args()
    params = load_params()
    kp = np.linspace(-200, 200, 401)
    kd = np.linspace(-10, 10, 201)
    KP, KD = np.meshgrid(kp, kd, indexing='ij')
    KP, KD = KP.ravel(), KD.ravel()
    n_grid = KP.size
    target = args.samples * n_grid

    c0 = time.process_time()
    plants = sample_plants(params, args.samples, seed=args.seed)
    t_sample = time.process_time() - c0
    print(f'{args.samples} parameter samples -> G1 from the physics: {t_sample:.3f} s CPU')

    # (a) all samples x a random subset of the grid.
    rng = np.random.default_rng(args.seed)
    pick = rng.choice(n_grid, args.subset, replace=False)
    timings: dict = {}
    c0 = time.process_time()
    m = evaluate_gains(plants, KP[pick], KD[pick], timings=timings)
    t_a = time.process_time() - c0
    rows_a = args.samples * args.subset
    frac = spec_fractions(m)
    print(f'(a) {args.samples} samples x {args.subset} random grid points = {rows_a} loops: {t_a:.2f} s CPU '
          f'({1e6 * t_a / rows_a:.2f} us per loop); stable share {frac["stable"].mean():.3f}')
    print('    stages: ' + ', '.join(f'{k} {timings.get(k, 0.0):.2f}' for k in STAGES))
    print(f'    extrapolated to {args.samples} x {n_grid} = {target} loops: {t_a * target / rows_a:.0f} s CPU')

    # (b) a few samples x the whole grid.
    few = sample_plants(params, args.full_grid_samples, seed=args.seed + 1)
    timings = {}
    c0 = time.process_time()
    evaluate_gains(few, KP, KD, timings=timings)
    t_b = time.process_time() - c0
    rows_b = args.full_grid_samples * n_grid
    print(f'(b) {args.full_grid_samples} samples x {n_grid} grid points = {rows_b} loops: {t_b:.2f} s CPU '
          f'({1e6 * t_b / rows_b:.2f} us per loop)')
    print('    stages: ' + ', '.join(f'{k} {timings.get(k, 0.0):.2f}' for k in STAGES))
    print(f'    extrapolated to {target} loops: {t_b * target / rows_b:.0f} s CPU on one core '
          f'(~{t_b * target / rows_b / 60:.1f} min); embarrassingly parallel over samples')
    return 0


if __name__ == '__main__':
    sys.exit(main())
