"""Benchmark of the discrete rig and the offline closed-loop simulation.

Prints: Rig.step() steps per second (cached exact ZOH) against a naive baseline that calls
scipy.linalg.expm every step (same run, same machine), and simulated seconds per wall second
of simulate(fidelity='rig') (Rig + DiscretePD in lockstep, recording every sample) and of the
linear loop.

Run: cd /work/main && eval "$(tools/flexcart env)" && python bench/bench_rig.py [--steps N]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT / 'tools', ROOT / 'ros2_ws' / 'src' / 'flexcart_plant', ROOT / 'ros2_ws' / 'src' / 'flexcart_controller'):
    sys.path.insert(0, str(p))

import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402

from flexcart_core.model import plant_matrices  # noqa: E402
from flexcart_core.params import load_params  # noqa: E402
from flexcart_core.quantizers import dac_output  # noqa: E402
from flexcart_core.rig import Rig  # noqa: E402
from flexcart_core.simulate import simulate  # noqa: E402


def best_of(fn, repeats=3):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument('--steps', type=int, default=20000)
    ap.add_argument('--duration', type=float, default=10.0)
    args = ap.parse_args()
    params = load_params()
    n = args.steps
    volts = 2.0 * np.sin(np.arange(n) * 0.003)

    def cached():
        rig = Rig(params)
        for v in volts:
            rig.step(v)

    A, B = plant_matrices(params)
    size = A.shape[0]

    def naive():
        # The same exact step, but the augmented expm recomputed every step (no cache).
        x = np.zeros(size)
        M = np.zeros((size + 1, size + 1))
        M[:size, :size] = A * 0.001
        M[:size, size:] = B * 0.001
        for v in volts[: n // 10]:
            E = scipy.linalg.expm(M)
            x = E[:size, :size] @ x + E[:size, size] * dac_output(v, params)

    t_cached = best_of(cached)
    t_naive = best_of(naive) * 10
    rate_cached = n / t_cached
    rate_naive = n / t_naive
    print(f'Rig.step (exact ZOH cached, D/A, encoders, stop checks): {rate_cached:,.0f} steps/s '
          f'({1e6 / rate_cached:.1f} us/step)')
    print(f'naive expm-per-step baseline (no D/A, no stops):        {rate_naive:,.0f} steps/s '
          f'({1e6 / rate_naive:.1f} us/step) -> cached is {rate_cached / rate_naive:.1f}x faster')

    for fid in ('rig', 'linear'):
        simulate(params, 20.0, 1.0, setpoint=0.01, duration=0.1, fidelity=fid)  # warm caches/imports
        t = best_of(lambda: simulate(params, 20.0, 1.0, setpoint=0.01, duration=args.duration, fidelity=fid))
        print(f"simulate(fidelity='{fid}') {args.duration:g} s at 1 kHz: {t:.3f} s wall -> "
              f'{args.duration / t:,.0f} simulated s per wall s')
    # A run with end-stop events (hits located by brentq inside the step).
    t = best_of(lambda: simulate(params, 20.0, 1.0, setpoint=0.6, duration=args.duration, fidelity='rig'), 1)
    print(f"simulate(fidelity='rig') into the end stop (0.6 m step): {args.duration / t:,.0f} simulated s per wall s")


if __name__ == '__main__':
    main()
