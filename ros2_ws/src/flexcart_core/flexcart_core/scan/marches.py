"""Stages 5-6 of the scan: the time marches that find the settling time and the overshoot of a batch
of step responses e(t) = sum_k r_k e^{p_k t} (one vectorized step for all points per sample).

Settling: backwards from a horizon where the envelope bound says the response is inside the band
for good, to the last sample outside; near-band local maxima met on the way are refined.
Overshoot: forwards from 0 until nothing later can beat the best sample peak.
"""
from __future__ import annotations

import numpy as np

from .refine import bracketed_root, evaluate, newton_extremum

# Time step of the march: STEP_FRACTION / |p| for every pole whose term still exceeds
# SIGNIFICANT * |Δ| (about 25 samples per period), and at most horizon / MIN_STEPS.
STEP_FRACTION = 0.25
SIGNIFICANT = 1e-7
MIN_STEPS = 200
MAX_STEPS = 6000            # longer marches (near the stability boundary) go to lti_stepinfo
RECHECK_EVERY = 16          # samples between step-size updates


def _step_sizes(absR, sigma, speed, t, horizon, amp):
    """Per-point step: STEP_FRACTION/|p| of the poles still significant at t, <= horizon/MIN_STEPS."""
    significant = absR * np.exp(-sigma * t[:, None]) >= SIGNIFICANT * amp[:, None]
    fastest = np.max(np.where(significant, speed, 0.0), axis=1)
    with np.errstate(divide='ignore'):
        h = np.where(fastest > 0, STEP_FRACTION / fastest, np.inf)
    return np.minimum(h, horizon / MIN_STEPS)


def band_horizon(absR, sigma, band):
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


def settling_march(R, P, absR, sigma, speed, horizon, amp, band, rows):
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
    if graze_ids:
        _take_exiting_grazes(Rr, Pr, band[rows], (graze_ids, graze_ts, graze_hs), failed, out_t, out_h)
    ok = ~failed
    result = np.full(m, np.nan)
    if ok.any():
        e_out = evaluate(Rr[ok], Pr[ok], out_t[ok])
        target = np.sign(e_out) * band[rows][ok]
        result[ok] = bracketed_root(Rr[ok], Pr[ok], target, out_t[ok], out_t[ok] + out_h[ok])
    return result, failed


def _take_exiting_grazes(Rr, Pr, band, grazes, failed, out_t, out_h) -> None:
    """Grazes later than the sample outside: the latest one that really leaves the band wins.
    grazes: lists of (point, sample time, step) arrays met by the march; out_t/out_h updated in place."""
    g = np.concatenate(grazes[0])
    gt = np.concatenate(grazes[1])
    gh = np.concatenate(grazes[2])
    use = ~failed[g]
    g, gt, gh = g[use], gt[use], gh[use]
    te = newton_extremum(Rr[g], Pr[g], gt, gt - gh, gt + gh)
    ee = np.abs(evaluate(Rr[g], Pr[g], te))
    exits = (ee > band[g]) & (te > out_t[g])
    g, te, nxt = g[exits], te[exits], (gt + gh)[exits]
    # Per point the latest exiting graze.
    latest = np.full(out_t.size, -np.inf)
    np.maximum.at(latest, g, te)
    pick = te == latest[g]
    out_h[g[pick]] = (nxt - te)[pick]
    out_t[g[pick]] = te[pick]


def overshoot_march(R, P, absR, sigma, speed, horizon, amp, s, rows):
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
    peak = _refined_peak(Rr, Pr, sl, (cand_ids, cand_ts, cand_hs, cand_top), best_v, failed)
    result = 100.0 * np.maximum(peak, 0.0) / amp[rows]
    result[failed] = np.nan
    return result, failed



def _refined_peak(Rr, Pr, sl, candidates, best_v, failed) -> np.ndarray:
    """Peak of s*e per point: the candidate sample maxima (lists of point, time, step, upper bound
    arrays) that may beat the best sample best_v, refined by Newton on de/dt = 0."""
    peak = np.zeros(best_v.size)
    if candidates[0]:
        g = np.concatenate(candidates[0])
        ct = np.concatenate(candidates[1])
        ch = np.concatenate(candidates[2])
        top = np.concatenate(candidates[3])
        use = (top >= best_v[g]) & ~failed[g]
        g, ct, ch = g[use], ct[use], ch[use]
        te = newton_extremum(Rr[g], Pr[g], ct, np.maximum(ct - ch, 0.0), ct + ch)
        val = sl[g] * evaluate(Rr[g], Pr[g], te)
        np.maximum.at(peak, g, val)
    return np.maximum(peak, np.where(np.isfinite(best_v), best_v, 0.0))   # a sample is a lower bound
