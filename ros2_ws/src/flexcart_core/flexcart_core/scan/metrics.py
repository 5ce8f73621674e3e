"""Stages 3-6 of the scan for a batch of closed loops: stability, residues, exact settling time and
overshoot (by the marches), dominant damping, SSE and the spec.

Residues of the step response: e(t) = y(t) - y_final = sum_k r_k e^{p_k t},
r_k = N(p_k)/(p_k D'(p_k)). Points with (nearly) repeated poles or a very slow march are handed to
the per-point exact `lti_stepinfo` (counted in `fallback_count`).
"""
from __future__ import annotations

import time

import numpy as np

from ..spec import feasible_mask
from ..stepinfo import lti_stepinfo, strictly_stable
from .marches import band_horizon, overshoot_march, settling_march
from .polynomials import companion_roots, horner, hurwitz_candidates

REPEATED_POLE_SEPARATION = 1e-6   # relative; below it residues cancel badly -> per-point fallback


def step_metrics(num: np.ndarray, roots: np.ndarray, stable: np.ndarray, *,
                 settling_band: float = 0.02, timings: dict | None = None):
    """Exact settling time (s) and overshoot (%) of num/prod(s - roots) for the stable rows.

    num: (M, a) closed-loop numerators scaled to the monic characteristic polynomial.
    Returns (settling (M,), overshoot (M,), fallback rows (list of indices))."""
    timings = timings if timings is not None else {}
    m_all = roots.shape[0]
    settling = np.full(m_all, np.nan)
    overshoot = np.full(m_all, np.nan)
    t0 = time.perf_counter()
    idx = np.flatnonzero(stable)
    if not idx.size:
        return settling, overshoot, []
    P = roots[idx]
    n = P.shape[1]
    # Residues of Y(s) = N(s)/(s D(s)) at the poles: r_k = N(p_k)/(p_k D'(p_k)).
    Nk, _ = horner(num[idx], P)
    diff = P[:, :, None] - P[:, None, :]
    diff[:, np.arange(n), np.arange(n)] = 1.0
    dD = np.prod(diff, axis=2)
    R = Nk / (P * dD)
    y_final = num[idx, -1] / np.real(np.prod(-P, axis=1))
    amp = np.abs(y_final)
    sep = np.min(np.where(np.eye(n, dtype=bool)[None], np.inf, np.abs(diff)), axis=(1, 2)) / np.max(np.abs(P), axis=1)
    repeated = (sep < REPEATED_POLE_SEPARATION) | ~np.all(np.isfinite(R), axis=1) | (amp == 0)
    # Conjugate pairs: keep the upper member with weight 2, drop the lower (same real signal).
    imag_tol = 1e-9 * np.abs(P)
    upper = P.imag > imag_tol
    lower = P.imag < -imag_tol
    R = np.where(upper, 2.0 * R, np.where(lower, 0.0, R))
    P = np.where(~upper & ~lower, P.real + 0j, P)
    order = np.argsort(lower, axis=1, kind='stable')
    P = np.take_along_axis(P, order, axis=1)
    R = np.take_along_axis(R, order, axis=1)
    keep = int(np.max(np.sum(~np.take_along_axis(lower, order, axis=1), axis=1))) if idx.size else 0
    P, R = P[:, :keep], R[:, :keep]
    timings['residues'] = timings.get('residues', 0.0) + time.perf_counter() - t0

    t0 = time.perf_counter()
    sigma = -P.real
    speed = np.abs(P)
    absR = np.abs(R)
    band = settling_band * amp
    horizon = band_horizon(absR, sigma, band)
    s = np.sign(y_final)
    fallback = set(np.flatnonzero(repeated).tolist())
    timings['march'] = timings.get('march', 0.0) + time.perf_counter() - t0

    t0 = time.perf_counter()
    ok_rows = np.flatnonzero(~repeated)
    ts, ts_fail = settling_march(R, P, absR, sigma, speed, horizon, amp, band, ok_rows)
    settling[idx[ok_rows]] = ts
    fallback.update(ok_rows[ts_fail].tolist())
    timings['settling'] = timings.get('settling', 0.0) + time.perf_counter() - t0

    t0 = time.perf_counter()
    os_, os_fail = overshoot_march(R, P, absR, sigma, speed, horizon, amp, s, ok_rows)
    overshoot[idx[ok_rows]] = os_
    fallback.update(ok_rows[os_fail].tolist())
    timings['overshoot'] = timings.get('overshoot', 0.0) + time.perf_counter() - t0
    return settling, overshoot, sorted(idx[sorted(fallback)].tolist()) if fallback else []


def dominant_damping(roots: np.ndarray) -> np.ndarray:
    """Damping ratio -Re(p)/|p| of the pole nearest the imaginary axis (1 for a real pole)."""
    k = np.argmax(roots.real, axis=1)
    p = roots[np.arange(roots.shape[0]), k]
    with np.errstate(divide='ignore', invalid='ignore'):
        return -p.real / np.abs(p)


def loop_metrics(open_num: np.ndarray, char: np.ndarray, sse: np.ndarray, *,
                 settling_band: float = 0.02, timings: dict | None = None) -> dict:
    """The batched core: stability, poles, settling time, overshoot, dominant damping, SSE, feasible.

    open_num (M, a), char (M, n+1): closed-loop numerator and characteristic polynomial rows."""
    timings = timings if timings is not None else {}
    t0 = time.perf_counter()
    lead = char[:, :1]
    monic = char / lead
    num = open_num / lead
    # Roots only where Routh leaves stability possible (a Hurwitz polynomial has positive
    # coefficients and a positive Routh column); elsewhere the loop is unstable for sure.
    candidates = np.flatnonzero(hurwitz_candidates(monic))
    roots = np.full((monic.shape[0], monic.shape[1] - 1), np.nan + 0j)
    if candidates.size:
        roots[candidates] = companion_roots(monic[candidates])
    eig_rows = int(candidates.size)
    timings['roots'] = timings.get('roots', 0.0) + time.perf_counter() - t0
    t0 = time.perf_counter()
    stable = np.zeros(monic.shape[0], bool)
    stable[candidates] = strictly_stable(roots[candidates])
    timings['stability'] = timings.get('stability', 0.0) + time.perf_counter() - t0
    settling, overshoot, fallback = step_metrics(num, roots, stable, settling_band=settling_band, timings=timings)
    t0 = time.perf_counter()
    for i in fallback:
        try:
            info = lti_stepinfo(num[i], monic[i], settling_band=settling_band)
        except ValueError:
            # Beyond lti_stepinfo's grid cap: a pole so close to the axis that the settling
            # time is tens of thousands of seconds. Left NaN (unresolved, so not feasible).
            continue
        settling[i], overshoot[i] = info['SettlingTime'], info['Overshoot']
    timings['fallback'] = timings.get('fallback', 0.0) + time.perf_counter() - t0
    damping = np.where(stable, dominant_damping(roots), np.nan)
    sse = np.where(stable, sse, np.nan)
    feasible = feasible_mask(stable, settling, overshoot, sse)
    return {'roots': roots, 'stable': stable, 'settling_time': settling, 'overshoot': overshoot,
            'damping_ratio': damping, 'sse': sse, 'feasible': feasible,
            'fallback_count': len(fallback), 'eig_rows': eig_rows}
