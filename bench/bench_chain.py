"""Benchmark: the Q5 chain study (flexcart_core.chain) per chain length and grid, and the report
section that uses it.

Run (in the flexcart environment, preferably on a quiet machine):
    cd /work/main && eval "$(tools/flexcart env)" && nice python bench/bench_chain.py
Times are CPU seconds of this process (time.process_time), best of --repeats.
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

from flexcart_core.params import load_params  # noqa: E402
from flexcart_core import chain
from flexcart_tools import report  # noqa: E402


def best_of(fn, repeats: int) -> float:
    best = float('inf')
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--carts', type=int, nargs='+', default=[2, 3, 4, 5, 6])
    args = ap.parse_args()
    params = load_params()
    grids = [(81, 81), (201, 101), (401, 201), (801, 401)]
    print('chain_case CPU seconds (scan + open-loop facts) per chain length and grid')
    print('carts ' + ''.join(f'{f"{a}x{b}":>12}' for a, b in grids))
    for n in args.carts:
        cells = []
        for a, b in grids:
            kp, kd = np.linspace(-200, 200, a), np.linspace(-10, 10, b)
            cells.append(best_of(lambda: chain.chain_case(params, n, kp, kd), args.repeats))
        print(f'{n:>5} ' + ''.join(f'{c:>12.3f}' for c in cells))
    sec = [s for s in report.SECTIONS if s.key == 'q5-chains']
    t = best_of(lambda: report.build_html(report.ReportContext(params), sec), args.repeats)
    print(f'report section q5-chains (N = 2, 3, 4 on 401x201, two figures): {t:.2f} s CPU')
    return 0


if __name__ == '__main__':
    sys.exit(main())
