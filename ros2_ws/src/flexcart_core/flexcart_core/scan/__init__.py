"""Batched gain-plane scan: stability, exact settling time and overshoot for every (Kp, Kd) at once.

The seed's method loops over the grid calling `isstable` and `stepinfo`; here every stage is one
vectorized pass over all points (no Python loop per point):

1. polynomials  the closed-loop characteristic polynomial is affine in (Kp, Kd):
                char = Cd*Gd + Cn*Gn, computed for the whole grid in one broadcast.
2. roots        a vectorized Routh table rules out the points that are unstable for sure
                (a coefficient or a first-column entry clearly negative); the others get
                np.linalg.eigvals of their batched companion matrices (M, n, n).
3. stability    every root strictly in the left half plane: Re(p) < -STABILITY_TOL * max(1, max|p|)
                (stepinfo.strictly_stable); marginal loops (pole at 0, pair on the axis) are
                not stable, here and in closed-loop alike.
4. residues     e(t) = y(t) - y_final = sum_k r_k e^{p_k t}, r_k = N(p_k)/(p_k D'(p_k)).
5. settling     a vectorized march in time (per-point step from the poles that still matter)
                finds the last sample outside the 2 % band and near-band local maxima; the
                band exit is refined by safeguarded Newton to 1e-10 s.
6. overshoot    the same march records the top local maxima of e; they are refined by Newton
                on de/dt = 0 (exact peak).
Points with (nearly) repeated poles or a very slow march are handed to the per-point exact
`lti_stepinfo` (counted in `fallback_count`).

Modules: polynomials (1-2), metrics (3-4, the batch's metrics and the spec), marches (5-6),
refine (evaluation and Newton refinement of e(t)), result (the grid scan and its ScanResult),
grid (the default gain grids).
"""
from __future__ import annotations

from .grid import DEFAULT_KD, DEFAULT_KP, DESIGN_KD, DESIGN_KP, grid
from .metrics import loop_metrics, step_metrics
from .polynomials import pd_loop_polynomials
from .result import STAGES, ScanResult, scan_block, scan_gain_plane

__all__ = ['DEFAULT_KD', 'DEFAULT_KP', 'DESIGN_KD', 'DESIGN_KP', 'STAGES', 'ScanResult', 'grid', 'loop_metrics',
           'pd_loop_polynomials', 'scan_block', 'scan_gain_plane', 'step_metrics']
