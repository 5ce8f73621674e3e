"""The error signal e(t) = sum_k r_k e^{p_k t} of a batch of step responses, and its roots and
extrema refined by safeguarded Newton (bisection when a step leaves the bracket)."""
from __future__ import annotations

import numpy as np


def evaluate(R, P, t, order: int = 0):
    """Re sum_k R_k P_k^order e^{P_k t} for rows (m, n) at times t (m,)."""
    z = np.exp(P * t[:, None])
    if order:
        z = z * P ** order
    return np.real(np.sum(R * z, axis=1))


def _eval_pair(R, P, t, order: int = 0):
    """(d/dt)^order e and (d/dt)^(order+1) e at t, from one exponential."""
    z = R * np.exp(P * t[:, None])
    if order:
        z = z * P ** order
    return np.real(np.sum(z, axis=1)), np.real(np.sum(z * P, axis=1))


def _safeguarded_newton(R, P, target, lo, hi, t, order: int, iterations: int = 60, tol: float = 1e-11):
    """Root of (d/dt)^order e = target in [lo, hi] (a sign change there), from t: Newton steps,
    bisection when a step leaves the bracket; only the unconverged rows keep iterating."""
    t = np.clip(t.astype(float), lo, hi)
    lo, hi = lo.astype(float).copy(), hi.astype(float).copy()
    flo, _ = _eval_pair(R, P, lo, order)
    flo = flo - target
    active = np.arange(t.size)
    for _ in range(iterations):
        if not active.size:
            break
        a = active
        f, df = _eval_pair(R[a], P[a], t[a], order)
        f = f - target[a]
        left = np.sign(f) == np.sign(flo[a])
        lo[a] = np.where(left, t[a], lo[a])
        flo[a] = np.where(left, f, flo[a])
        hi[a] = np.where(left, hi[a], t[a])
        with np.errstate(divide='ignore', invalid='ignore'):
            step = f / df
        nt = t[a] - step
        converged = (np.abs(step) < tol) & np.isfinite(step) | (f == 0.0) | (hi[a] - lo[a] < tol)
        bad = ~np.isfinite(nt) | (nt < lo[a]) | (nt > hi[a])
        t[a] = np.where(converged, np.where(np.isfinite(nt) & ~bad, nt, t[a]), np.where(bad, 0.5 * (lo[a] + hi[a]), nt))
        active = a[~converged]
    return t


def newton_extremum(R, P, t0, lo, hi):
    """t in [lo, hi] with de/dt = 0 near t0 (the sample local maximum at t0); if de/dt has no sign
    change in the bracket the sample itself is returned."""
    f_lo = evaluate(R, P, lo, 1)
    f_hi = evaluate(R, P, hi, 1)
    change = np.sign(f_lo) != np.sign(f_hi)
    t = t0.astype(float).copy()
    if change.any():
        c = np.flatnonzero(change)
        t[c] = _safeguarded_newton(R[c], P[c], np.zeros(c.size), lo[c], hi[c], t0[c], 1)
    return t


def bracketed_root(R, P, target, lo, hi):
    """t in [lo, hi] with e(t) = target where (e(lo) - target)(e(hi) - target) <= 0."""
    flo = evaluate(R, P, lo) - target
    fhi = evaluate(R, P, hi) - target
    with np.errstate(divide='ignore', invalid='ignore'):
        start = np.where(fhi != flo, lo - flo * (hi - lo) / (fhi - flo), 0.5 * (lo + hi))
    start = np.where(np.isfinite(start), start, 0.5 * (lo + hi))
    return _safeguarded_newton(R, P, target, lo, hi, start, 0)
