"""The default gain grids, (min, max, points) triples, and the grid they stand for."""
from __future__ import annotations

import numpy as np

# The assignment's gain plane at the resolution of `flexcart scan` (1 V/m x 0.1 V*s/m). A 2-, 3-
# or 4-cart scan of it takes 0.3-0.6 s CPU here (bench/bench_chain.py), so longer chains need no
# coarser grid. Finer grids can land on points a hair inside the stability boundary (a mode with
# Re ~ -1e-3 1/s, settling in thousands of seconds) that the scan hands to the per-point stepinfo:
# 801 x 401 takes 13 s (N = 3) and 30-100 s (N = 4) for one or two such points.
DEFAULT_KP = (-200.0, 200.0, 401)
DEFAULT_KD = (-10.0, 10.0, 201)
# The robust design's grid, coarser than the scan: the robust share is evaluated for every sample
# at every nominal-feasible point. Kp <= 0 is never stable (the characteristic polynomial's
# constant term is Kp*b0).
DESIGN_KP = (0.0, 200.0, 101)
DESIGN_KD = (-10.0, 10.0, 101)


def grid(spec) -> np.ndarray:
    """np.linspace(min, max, n) of a (min, max, n) triple."""
    lo, hi, n = spec
    return np.linspace(float(lo), float(hi), int(n))
