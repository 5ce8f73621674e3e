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
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .closedloop import DEFAULT_TAU, PD_FORMS, SPEC_OVERSHOOT, SPEC_SETTLING_TIME, SPEC_SSE
from .stepinfo import lti_stepinfo, strictly_stable

# 'march' is the shared time march that brackets both the band exit and the peaks.
STAGES = ('polynomials', 'roots', 'stability', 'residues', 'march', 'settling', 'overshoot', 'fallback')
# Time step of the march: STEP_FRACTION / |p| for every pole whose term still exceeds
# SIGNIFICANT * |Δ| (about 25 samples per period), and at most horizon / MIN_STEPS.
STEP_FRACTION = 0.25
SIGNIFICANT = 1e-7
MIN_STEPS = 200
MAX_STEPS = 6000            # longer marches (near the stability boundary) go to lti_stepinfo
RECHECK_EVERY = 16          # samples between step-size updates
CHUNK_ROWS = 100_000        # grid points per batch (the default 401 x 201 grid is one batch)
REPEATED_POLE_SEPARATION = 1e-6   # relative; below it residues cancel badly -> per-point fallback


# ------------------------------------------------------------------------------------------
# 1. polynomials
# ------------------------------------------------------------------------------------------

def pd_loop_polynomials(plant_num, plant_den, kp, kd, tau: float = DEFAULT_TAU,
                        form: str = 'filtered-derivative'):
    """Closed-loop numerator (M, a) and characteristic polynomial (M, n+1), highest power first.

    plant_num/plant_den: (nb,) / (nd,) or per-point (M, nb) / (M, nd); kp, kd: (M,) (V/m, V*s/m)."""
    if form not in PD_FORMS:
        raise ValueError(f'unknown PD form {form!r}')
    kp = np.asarray(kp, dtype=float).ravel()
    kd = np.asarray(kd, dtype=float).ravel()
    m = kp.size
    gn = np.atleast_2d(np.asarray(plant_num, dtype=float))
    gd = np.atleast_2d(np.asarray(plant_den, dtype=float))
    c1 = kp * tau + kd if form == 'filtered-derivative' else kd.copy()
    nb, nd = gn.shape[1], gd.shape[1]
    # Cn*Gn with Cn = c1 s + kp: length nb + 1.
    open_num = np.zeros((m, nb + 1))
    open_num[:, :nb] += c1[:, None] * gn
    open_num[:, 1:] += kp[:, None] * gn
    # Cd*Gd with Cd = tau s + 1: length nd + 1.
    open_den = np.zeros((max(m, gd.shape[0]), nd + 1))
    open_den[:, :nd] += tau * gd
    open_den[:, 1:] += gd
    open_den = np.broadcast_to(open_den, (m, nd + 1))
    char = open_den.copy()
    char[:, nd + 1 - (nb + 1):] += open_num
    if tau == 0.0:
        char = char[:, 1:]
        open_den = open_den[:, 1:]
    # Final value theorem: e_ss = open_den(0)/char(0) (exactly 0 for a type-1 plant).
    with np.errstate(divide='ignore', invalid='ignore'):
        sse = open_den[:, -1] / char[:, -1]
    return open_num, char, sse


# ------------------------------------------------------------------------------------------
# 2. roots
# ------------------------------------------------------------------------------------------

def _horner(coeffs: np.ndarray, z: np.ndarray):
    """p(z) and p'(z) for rows of real coefficients (M, n+1) at complex points (M, k)."""
    p = np.broadcast_to(coeffs[:, :1], z.shape).astype(complex)
    dp = np.zeros_like(p)
    for j in range(1, coeffs.shape[1]):
        dp = dp * z + p
        p = p * z + coeffs[:, j:j + 1]
    return p, dp


def companion_roots(monic: np.ndarray) -> np.ndarray:
    """Roots of each monic row (M, n+1) as eigenvalues of the batched companion matrices."""
    m, n1 = monic.shape
    n = n1 - 1
    comp = np.zeros((m, n, n))
    comp[:, 0, :] = -monic[:, 1:]
    comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
    return np.linalg.eigvals(comp)


def routh_first_column(monic: np.ndarray) -> np.ndarray:
    """First column of the Routh table of every row (M, n+1) -> (M, n+1) (vectorized)."""
    m, n1 = monic.shape
    width = (n1 + 1) // 2
    prev = np.zeros((m, width + 1))
    cur = np.zeros((m, width + 1))
    prev[:, :len(range(0, n1, 2))] = monic[:, 0::2]
    cur[:, :len(range(1, n1, 2))] = monic[:, 1::2]
    first = np.empty((m, n1))
    first[:, 0] = prev[:, 0]
    first[:, 1] = cur[:, 0]
    with np.errstate(divide='ignore', invalid='ignore'):
        for i in range(2, n1):
            nxt = np.zeros_like(prev)
            nxt[:, :-1] = (cur[:, :1] * prev[:, 1:] - prev[:, :1] * cur[:, 1:]) / cur[:, :1]
            prev, cur = cur, nxt
            first[:, i] = cur[:, 0]
    return first


def hurwitz_candidates(monic: np.ndarray) -> np.ndarray:
    """Rows that may be Hurwitz: every coefficient positive and no Routh first-column entry
    clearly negative. The rest are unstable for sure; the candidates get their eigenvalues."""
    first = routh_first_column(monic)
    scale = np.max(np.abs(monic), axis=1, keepdims=True)
    clearly_negative = np.any(first < -1e-9 * scale, axis=1)
    # Zero-row rule: an exact zero in the first column makes the next row 0/0 (NaN, or inf);
    # such a polynomial has roots on the axis (or to its right): not Hurwitz.
    undefined = ~np.all(np.isfinite(first), axis=1)
    return np.all(monic > 0.0, axis=1) & ~clearly_negative & ~undefined


# ------------------------------------------------------------------------------------------
# 4-6. residues, settling, overshoot
# ------------------------------------------------------------------------------------------

def _eval(R, P, t, order: int = 0):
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


def _newton_extremum(R, P, t0, lo, hi):
    """t in [lo, hi] with de/dt = 0 near t0 (the sample local maximum at t0); if de/dt has no sign
    change in the bracket the sample itself is returned."""
    f_lo = _eval(R, P, lo, 1)
    f_hi = _eval(R, P, hi, 1)
    change = np.sign(f_lo) != np.sign(f_hi)
    t = t0.astype(float).copy()
    if change.any():
        c = np.flatnonzero(change)
        t[c] = _safeguarded_newton(R[c], P[c], np.zeros(c.size), lo[c], hi[c], t0[c], 1)
    return t


def _bracketed_root(R, P, target, lo, hi):
    """t in [lo, hi] with e(t) = target where (e(lo) - target)(e(hi) - target) <= 0."""
    flo = _eval(R, P, lo) - target
    fhi = _eval(R, P, hi) - target
    with np.errstate(divide='ignore', invalid='ignore'):
        start = np.where(fhi != flo, lo - flo * (hi - lo) / (fhi - flo), 0.5 * (lo + hi))
    start = np.where(np.isfinite(start), start, 0.5 * (lo + hi))
    return _safeguarded_newton(R, P, target, lo, hi, start, 0)


def _step_sizes(absR, sigma, speed, t, horizon, amp):
    """Per-point step: STEP_FRACTION/|p| of the poles still significant at t, <= horizon/MIN_STEPS."""
    significant = absR * np.exp(-sigma * t[:, None]) >= SIGNIFICANT * amp[:, None]
    fastest = np.max(np.where(significant, speed, 0.0), axis=1)
    with np.errstate(divide='ignore'):
        h = np.where(fastest > 0, STEP_FRACTION / fastest, np.inf)
    return np.minimum(h, horizon / MIN_STEPS)


def _band_horizon(absR, sigma, band):
    """Smallest T with sum_k |r_k| e^{-sigma_k T} <= band (the response is inside for t >= T).

    Newton on the convex decreasing bound from the largest single-term time (a lower bound)
    approaches T from below; a tiny margin and a check keep the result on the safe side."""
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        single = np.where(absR > 0, np.log(np.maximum(absR / band[:, None], 1.0)) / sigma, 0.0)
        loose = np.max(np.where(absR > 0, np.log(np.maximum(absR * absR.shape[1] / band[:, None], 1.0)) / sigma,
                                0.0), axis=1)
        t = np.max(single, axis=1)
        for _ in range(8):
            terms = absR * np.exp(-sigma * t[:, None])
            f = terms.sum(axis=1) - band
            df = -(terms * sigma).sum(axis=1)
            t = np.where((f > 0) & (df < 0), t - f / df, t)
        t = t * (1 + 1e-9) + 1e-12
        ok = (absR * np.exp(-sigma * t[:, None])).sum(axis=1) <= band
    return np.where(ok, t, loose + 1e-9)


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
    Nk, _ = _horner(num[idx], P)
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
    horizon = _band_horizon(absR, sigma, band)
    s = np.sign(y_final)
    fallback = set(np.flatnonzero(repeated).tolist())
    timings['march'] = timings.get('march', 0.0) + time.perf_counter() - t0

    t0 = time.perf_counter()
    ok_rows = np.flatnonzero(~repeated)
    ts, ts_fail = _settling_march(R, P, absR, sigma, speed, horizon, amp, band, ok_rows)
    settling[idx[ok_rows]] = ts
    fallback.update(ok_rows[ts_fail].tolist())
    timings['settling'] = timings.get('settling', 0.0) + time.perf_counter() - t0

    t0 = time.perf_counter()
    os_, os_fail = _overshoot_march(R, P, absR, sigma, speed, horizon, amp, s, ok_rows)
    overshoot[idx[ok_rows]] = os_
    fallback.update(ok_rows[os_fail].tolist())
    timings['overshoot'] = timings.get('overshoot', 0.0) + time.perf_counter() - t0
    return settling, overshoot, sorted(idx[sorted(fallback)].tolist()) if fallback else []


def _settling_march(R, P, absR, sigma, speed, horizon, amp, band, rows):
    """Last exit from the band, marching backwards from the horizon (where the bound says the
    response is inside for good) to the first sample outside it. Near-band local maxima of |e|
    met on the way are refined (an excursion between samples). Arrays are compacted to the
    points still marching at every step-size update."""
    m = rows.size
    out_t = np.full(m, np.nan)         # the latest time outside the band
    out_h = np.zeros(m)                # and the step to the next sample, which is inside
    # Every near-band local maximum met (point, sample time, step): all are refined at the end,
    # since with a very lightly damped pole many successive peaks sit within sampling error of
    # the band.
    graze_ids, graze_ts, graze_hs = [], [], []
    failed = np.zeros(m, bool)
    # Local (compacted) state of the marching points.
    ids = np.arange(m)
    Rr, Pr, Ar, Sr, Vr = R[rows], P[rows], absR[rows], sigma[rows], speed[rows]
    ampl, bandl, horl = amp[rows], band[rows], horizon[rows]
    # Start two steps beyond the horizon: a near-band peak just before it is then seen as a
    # local maximum (three samples) like any other.
    t = horl + 2.0 * _step_sizes(Ar, Sr, Vr, horl, horl, ampl)
    e1 = np.full(m, np.nan)
    e2 = np.full(m, np.nan)
    Rl, Pl, Al, Sl, Vl = Rr, Pr, Ar, Sr, Vr
    steps = 0
    while ids.size:
        if steps % RECHECK_EVERY == 0:
            if steps >= MAX_STEPS:
                failed[ids] = True
                break
            h = _step_sizes(Al, Sl, Vl, t, horl, ampl)
            # Going back, poles that matter earlier set the step: take it from one window earlier.
            h = np.minimum(h, _step_sizes(Al, Sl, Vl, np.maximum(t - RECHECK_EVERY * h, 0.0), horl, ampl))
            z = np.exp(Pl * t[:, None])
            # Backwards the terms grow; a pole not significant anywhere in the window may
            # overflow its factor: clip it (its term stays negligible, the refinement is exact).
            w = np.exp(np.minimum(-Pl.real * h[:, None], 600.0) - 1j * Pl.imag * h[:, None])
        else:
            z *= w
        e = np.abs(np.real(np.sum(Rl * z, axis=1)))
        # Local max of |e| at the later sample (t + h), near the band but inside it.
        near = (e1 >= e) & (e1 >= e2) & (e1 >= 0.9 * bandl) & (e1 <= bandl)
        if near.any():
            graze_ids.append(ids[near])
            graze_ts.append((t + h)[near])
            graze_hs.append(h[near])
        out = (e > bandl) | (t <= 0.0)
        e2 = e1
        e1 = e
        steps += 1
        if out.any():
            done = ids[out]
            out_t[done] = np.maximum(t[out], 0.0)
            out_h[done] = h[out]
            keep = ~out
            ids, t, h, z, w, e1, e2 = ids[keep], t[keep], h[keep], z[keep], w[keep], e1[keep], e2[keep]
            Rl, Pl, Al, Sl, Vl = Rl[keep], Pl[keep], Al[keep], Sl[keep], Vl[keep]
            ampl, bandl, horl = ampl[keep], bandl[keep], horl[keep]
        t = t - h
    # Grazes later than the sample outside: the latest one that really leaves the band wins.
    if graze_ids:
        g = np.concatenate(graze_ids)
        gt = np.concatenate(graze_ts)
        gh = np.concatenate(graze_hs)
        use = ~failed[g]
        g, gt, gh = g[use], gt[use], gh[use]
        te = _newton_extremum(Rr[g], Pr[g], gt, gt - gh, gt + gh)
        ee = np.abs(_eval(Rr[g], Pr[g], te))
        exits = (ee > band[rows][g]) & (te > out_t[g])
        g, te, nxt = g[exits], te[exits], (gt + gh)[exits]
        # Per point the latest exiting graze.
        latest = np.full(m, -np.inf)
        np.maximum.at(latest, g, te)
        pick = te == latest[g]
        out_h[g[pick]] = (nxt - te)[pick]
        out_t[g[pick]] = te[pick]
    ok = ~failed
    result = np.full(m, np.nan)
    if ok.any():
        e_out = _eval(Rr[ok], Pr[ok], out_t[ok])
        target = np.sign(e_out) * band[rows][ok]
        result[ok] = _bracketed_root(Rr[ok], Pr[ok], target, out_t[ok], out_t[ok] + out_h[ok])
    return result, failed


def _overshoot_march(R, P, absR, sigma, speed, horizon, amp, s, rows):
    """Peak of s*e, marching forward from 0 until nothing later can beat the best sample peak:
    the bound U(t) = sum |r| e^{-sigma t} is below it (or below 1e-5 |Δ|, 1e-3 percentage
    points), or the slowest pole is real and dominates all the others with s*e < 0 from there on.
    Every sample local maximum within the sampling error (1 % of U) of the best one is refined by
    Newton on de/dt = 0: with a lightly damped pole many successive peaks are that close."""
    m = rows.size
    best_v = np.full(m, -np.inf)          # best sample value of s*e
    cand_ids, cand_ts, cand_hs, cand_top = [], [], [], []
    failed = np.zeros(m, bool)
    Rr, Pr, Ar, Sr, Vr = R[rows], P[rows], absR[rows], sigma[rows], speed[rows]
    ampl, horl, sl = amp[rows], horizon[rows], s[rows]
    # The slowest pole of each point; the tail certificate applies when it is real and strictly
    # slowest (every other term then decays faster relative to it).
    slow = np.argmin(Sr, axis=1)
    slow_sigma = np.take_along_axis(Sr, slow[:, None], axis=1)[:, 0]
    slow_real = np.take_along_axis(Pr.imag, slow[:, None], axis=1)[:, 0] == 0.0
    others_slower = np.all((Sr > slow_sigma[:, None]) | (np.arange(Sr.shape[1])[None] == slow[:, None]) | (Ar == 0),
                           axis=1)
    slow_sign = sl * np.sign(np.take_along_axis(Rr, slow[:, None], axis=1)[:, 0].real)
    certifiable = slow_real & others_slower & (slow_sign < 0)
    ids = np.arange(m)
    Rl, Pl, Al, Sl, Vl, sll = Rr, Pr, Ar, Sr, Vr, sl
    slowl, cert = slow, certifiable
    bv = np.full(m, -np.inf)
    bound = Al.sum(axis=1)
    t = np.zeros(m)
    e1 = np.full(m, np.nan)
    e2 = np.full(m, np.nan)
    steps = 0
    while ids.size:
        if steps % RECHECK_EVERY == 0:
            if steps:
                terms = Al * np.exp(-Sl * t[:, None])
                bound = terms.sum(axis=1)
                tail_slow = np.take_along_axis(terms, slowl[:, None], axis=1)[:, 0]
                finished = (bound < np.maximum(bv, 1e-5 * ampl)) | (cert & (2.0 * tail_slow > bound))
                if finished.any():
                    best_v[ids[finished]] = bv[finished]
                    keep = ~finished
                    ids, t, e1, e2, bv, bound = ids[keep], t[keep], e1[keep], e2[keep], bv[keep], bound[keep]
                    Rl, Pl, Al, Sl, Vl, sll = Rl[keep], Pl[keep], Al[keep], Sl[keep], Vl[keep], sll[keep]
                    slowl, cert, ampl, horl = slowl[keep], cert[keep], ampl[keep], horl[keep]
                    if not ids.size:
                        break
            if steps >= MAX_STEPS:
                failed[ids] = True
                break
            h = _step_sizes(Al, Sl, Vl, t, horl, ampl)
            z = np.exp(Pl * t[:, None])
            w = np.exp(Pl * h[:, None])
        z *= w
        t = t + h
        e = sll * np.real(np.sum(Rl * z, axis=1))
        # A local maximum at the previous sample that may be the global one.
        local = (e1 >= e2) & (e1 >= e) & (e1 + 0.01 * bound >= bv)
        if local.any():
            cand_ids.append(ids[local])
            cand_ts.append((t - h)[local])
            cand_hs.append(h[local])
            cand_top.append(e1[local] + 0.01 * bound[local])
            bv = np.where(local, np.maximum(bv, e1), bv)
        e2 = e1
        e1 = e
        steps += 1
    if ids.size:
        best_v[ids] = bv
    peak = np.zeros(m)
    if cand_ids:
        g = np.concatenate(cand_ids)
        ct = np.concatenate(cand_ts)
        ch = np.concatenate(cand_hs)
        top = np.concatenate(cand_top)
        use = (top >= best_v[g]) & ~failed[g]
        g, ct, ch = g[use], ct[use], ch[use]
        te = _newton_extremum(Rr[g], Pr[g], ct, np.maximum(ct - ch, 0.0), ct + ch)
        val = sl[g] * _eval(Rr[g], Pr[g], te)
        np.maximum.at(peak, g, val)
    peak = np.maximum(peak, np.where(np.isfinite(best_v), best_v, 0.0))   # a sample is a lower bound
    result = 100.0 * np.maximum(peak, 0.0) / amp[rows]
    result[failed] = np.nan
    return result, failed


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
    feasible = (stable & (settling < SPEC_SETTLING_TIME) & (overshoot < SPEC_OVERSHOOT)
                & (np.abs(np.nan_to_num(sse, nan=np.inf)) < SPEC_SSE))
    return {'roots': roots, 'stable': stable, 'settling_time': settling, 'overshoot': overshoot,
            'damping_ratio': damping, 'sse': sse, 'feasible': feasible,
            'fallback_count': len(fallback), 'eig_rows': eig_rows}


def chunked_loop_metrics(open_num, char, sse, *, settling_band: float = 0.02, timings: dict | None = None,
                         chunk_rows: int = CHUNK_ROWS) -> dict:
    """loop_metrics over row chunks: the rows are independent, and chunks keep the work arrays
    (M x n x n companions, M x n complex terms) cache- and memory-friendly for large grids."""
    rows = char.shape[0]
    if rows <= chunk_rows:
        return loop_metrics(open_num, char, sse, settling_band=settling_band, timings=timings)
    parts = [loop_metrics(open_num[a:a + chunk_rows], char[a:a + chunk_rows], sse[a:a + chunk_rows],
                          settling_band=settling_band, timings=timings) for a in range(0, rows, chunk_rows)]
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if isinstance(parts[0][k], np.ndarray)}
    out['fallback_count'] = sum(p['fallback_count'] for p in parts)
    out['eig_rows'] = sum(p['eig_rows'] for p in parts)
    return out


# ------------------------------------------------------------------------------------------
# The gain-plane scan
# ------------------------------------------------------------------------------------------

@dataclass
class ScanResult:
    """Maps over the grid, indexed [i_kp, j_kd]. Times in s, overshoot in percent; NaN where
    unstable. poles: (Nkp, Nkd, n) closed-loop poles, NaN where the Routh table already shows
    the loop unstable (no eigenvalues computed there)."""
    kp_values: np.ndarray
    kd_values: np.ndarray
    tau: float
    form: str
    stable: np.ndarray
    settling_time: np.ndarray
    overshoot: np.ndarray
    damping_ratio: np.ndarray
    sse: np.ndarray
    feasible: np.ndarray
    poles: np.ndarray
    fallback_count: int = 0
    eig_rows: int = 0
    timings: dict = field(default_factory=dict)

    @property
    def stable_count(self) -> int:
        return int(self.stable.sum())

    @property
    def feasible_count(self) -> int:
        return int(self.feasible.sum())

    def best_feasible(self):
        """(kp, kd, settling_time, overshoot) of the feasible point with the shortest settling time."""
        if not self.feasible.any():
            return None
        ts = np.where(self.feasible, self.settling_time, np.inf)
        i, j = np.unravel_index(int(np.argmin(ts)), ts.shape)
        return (float(self.kp_values[i]), float(self.kd_values[j]), float(self.settling_time[i, j]),
                float(self.overshoot[i, j]))

    def feasible_ranges(self):
        """({'min','max'} of Kp, of Kd) over the feasible points, or None."""
        if not self.feasible.any():
            return None, None
        i, j = np.nonzero(self.feasible)
        return ({'min': float(self.kp_values[i].min()), 'max': float(self.kp_values[i].max())},
                {'min': float(self.kd_values[j].min()), 'max': float(self.kd_values[j].max())})

    def summary(self) -> dict:
        kp_range, kd_range = self.feasible_ranges()
        best = self.best_feasible()
        return {
            'grid': {'kp': {'min': float(self.kp_values[0]), 'max': float(self.kp_values[-1]), 'n': int(self.kp_values.size)},
                     'kd': {'min': float(self.kd_values[0]), 'max': float(self.kd_values[-1]), 'n': int(self.kd_values.size)},
                     'points': int(self.stable.size)},
            'tau': self.tau, 'pd_form': self.form,
            'stable_count': self.stable_count,
            'feasible_count': self.feasible_count,
            'feasible_kp_range': kp_range,
            'feasible_kd_range': kd_range,
            'best_feasible': None if best is None else
            {'kp': best[0], 'kd': best[1], 'settling_time': best[2], 'overshoot': best[3]},
            'requirements': {'settling_time_lt': SPEC_SETTLING_TIME, 'overshoot_lt': SPEC_OVERSHOOT, 'abs_sse_lt': SPEC_SSE},
            'fallback_points': self.fallback_count,
            'timings_s': {k: float(v) for k, v in self.timings.items()},
        }

    def save_npz(self, path) -> None:
        np.savez_compressed(path, kp=self.kp_values, kd=self.kd_values, stable=self.stable,
                            settling_time=self.settling_time, overshoot=self.overshoot,
                            damping_ratio=self.damping_ratio, sse=self.sse, feasible=self.feasible,
                            poles=self.poles, tau=self.tau, pd_form=self.form)


def scan_block(plant_num, plant_den, kp, kd, tau: float, form: str, settling_band: float = 0.02) -> dict:
    """One task of a scan: loop_metrics for the grid points (kp[i], kd[i]) (flattened)."""
    timings: dict = {}
    t0 = time.perf_counter()
    open_num, char, sse = pd_loop_polynomials(plant_num, plant_den, kp, kd, tau, form)
    timings['polynomials'] = time.perf_counter() - t0
    out = loop_metrics(open_num, char, sse, settling_band=settling_band, timings=timings)
    out['timings'] = timings
    return out


def scan_gain_plane(plant_num, plant_den, kp_values, kd_values, tau: float = DEFAULT_TAU,
                    form: str = 'filtered-derivative', *, settling_band: float = 0.02,
                    backend=None, progress=None) -> ScanResult:
    """Scan the (Kp, Kd) grid for the PD loop around G1 = plant_num/plant_den (unity feedback).

    The grid points are split into tasks of cluster.TASK_ROWS points (the same split for every
    backend); backend: cluster.SerialBackend (default) or cluster.DaskBackend; progress: a
    cluster.Progress (or None). timings_s sums the tasks' stage times (on whatever ran them)."""
    from . import cluster
    kp_values = np.asarray(kp_values, dtype=float).ravel()
    kd_values = np.asarray(kd_values, dtype=float).ravel()
    backend = backend if backend is not None else cluster.SerialBackend()
    t_all = time.perf_counter()
    pn = np.asarray(plant_num, dtype=float)
    pd = np.asarray(plant_den, dtype=float)
    points = kp_values.size * kd_values.size
    stride = cluster.scan_stride(points, cluster.TASK_ROWS)
    # Task b: the flat points b::stride of meshgrid(kp, kd, indexing='ij'), built on the worker.
    tasks = [(pn, pd, kp_values, kd_values, b, stride, float(tau), form, settling_band) for b in range(stride)]
    maps = cluster.ScanMaps(points, stride)       # filled as the tasks' results come in
    parts = backend.map(cluster.scan_task, tasks, progress=progress, on_result=maps.add)
    timings: dict = {}
    for part in parts:
        for k, v in part['timings'].items():
            timings[k] = timings.get(k, 0.0) + v
    out = maps.maps
    timings['total'] = time.perf_counter() - t_all
    shape = (kp_values.size, kd_values.size)
    return ScanResult(kp_values=kp_values, kd_values=kd_values, tau=float(tau), form=form,
                      stable=out['stable'].reshape(shape), settling_time=out['settling_time'].reshape(shape),
                      overshoot=out['overshoot'].reshape(shape), damping_ratio=out['damping_ratio'].reshape(shape),
                      sse=out['sse'].reshape(shape), feasible=out['feasible'].reshape(shape),
                      poles=out['roots'].reshape(shape + (-1,)),
                      fallback_count=int(sum(p['fallback_count'] for p in parts)),
                      eig_rows=int(sum(p['eig_rows'] for p in parts)), timings=timings)


# ------------------------------------------------------------------------------------------
# Figures and files
# ------------------------------------------------------------------------------------------

def write_scan_outputs(result: ScanResult, out_dir, extra: dict | None = None, figures: bool = True):
    """scan.json (summary + extra), scan.npz and the PNG figures in out_dir.

    Returns (summary dict as written, {name: path})."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = result.summary()
    summary.update(extra or {})
    from .common import to_jsonable
    (out / 'scan.json').write_text(json.dumps(to_jsonable(summary), indent=2, allow_nan=False) + '\n')
    result.save_npz(out / 'scan.npz')
    files = {'json': str(out / 'scan.json'), 'npz': str(out / 'scan.npz')}
    if figures:
        files.update(scan_figures(result, out))
    return summary, files


def scan_figures(result: ScanResult, out: Path) -> dict:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    KP, KD = np.meshgrid(result.kp_values, result.kd_values, indexing='ij')
    extent = [result.kp_values[0], result.kp_values[-1], result.kd_values[0], result.kd_values[-1]]
    files = {}

    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.imshow(result.stable.T.astype(float), origin='lower', extent=extent, aspect='auto',
              cmap='RdYlGn', vmin=0, vmax=1, interpolation='nearest')
    ax.set_xlabel('Kp (V/m)')
    ax.set_ylabel('Kd (V s/m)')
    ax.set_title(f'Closed-loop stability (green: stable, {result.stable_count} of {result.stable.size} points)')
    fig.tight_layout()
    files['stability'] = str(out / 'stability_map.png')
    fig.savefig(files['stability'], dpi=110)
    plt.close(fig)

    # The 3-D surfaces show the stable region's bounding box (the rest is NaN).
    if result.stable.any():
        si, sj = np.nonzero(result.stable)
        box = (slice(max(si.min() - 1, 0), si.max() + 2), slice(max(sj.min() - 1, 0), sj.max() + 2))
    else:
        box = (slice(None), slice(None))

    def surface(values, name, zlabel, title, clip=None):
        v = np.where(result.stable, values, np.nan)
        if clip is not None:
            v = np.where(v > clip, np.nan, v)
        v, kpb, kdb = v[box], KP[box], KD[box]
        fig = plt.figure(figsize=(7.5, 5.5))
        ax = fig.add_subplot(projection='3d')
        step_kp = max(1, v.shape[0] // 120)
        step_kd = max(1, v.shape[1] // 120)
        ax.plot_surface(kpb[::step_kp, ::step_kd], kdb[::step_kp, ::step_kd], v[::step_kp, ::step_kd],
                        cmap='viridis', linewidth=0, antialiased=False)
        ax.set_xlabel('Kp (V/m)')
        ax.set_ylabel('Kd (V s/m)')
        ax.set_zlabel(zlabel)
        ax.set_title(title)
        fig.tight_layout()
        path = str(out / f'{name}.png')
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path

    files['settling_surface'] = surface(result.settling_time, 'settling_time_surface', 'settling time (s)',
                                        'Settling time (2 %) over the stable region (clipped at 20 s)', clip=20.0)
    files['overshoot_surface'] = surface(result.overshoot, 'overshoot_surface', 'overshoot (%)',
                                         'Overshoot over the stable region (clipped at 100 %)', clip=100.0)
    files['damping_surface'] = surface(result.damping_ratio, 'damping_ratio_surface', 'damping ratio',
                                       'Damping ratio of the dominant poles')

    fig, ax = plt.subplots(figsize=(7, 4.5))
    code = np.where(result.feasible, 2, np.where(result.stable, 1, 0)).T
    from matplotlib.colors import ListedColormap
    ax.imshow(code, origin='lower', extent=extent, aspect='auto', interpolation='nearest',
              cmap=ListedColormap(['#dddddd', '#9ecae1', '#238b45']), vmin=0, vmax=2)
    best = result.best_feasible()
    if best:
        ax.plot(best[0], best[1], 'r*', ms=12, label=f'best: Kp={best[0]:g}, Kd={best[1]:g}, Ts={best[2]:.3f} s')
        ax.legend(loc='upper left', fontsize=8)
    ax.set_xlabel('Kp (V/m)')
    ax.set_ylabel('Kd (V s/m)')
    ax.set_title(f'Feasible region (green, {result.feasible_count} points): Ts < 5 s, OS < 10 %, |SSE| < 5 %\n'
                 'blue: stable but failing a requirement, grey: unstable', fontsize=9)
    fig.tight_layout()
    files['feasible'] = str(out / 'feasible_region.png')
    fig.savefig(files['feasible'], dpi=110)
    plt.close(fig)
    return files
