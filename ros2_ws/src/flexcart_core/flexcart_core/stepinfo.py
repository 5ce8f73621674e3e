"""Step-response metrics with MATLAB `stepinfo` field names and definitions.

Definitions (Δ = y_final - y_initial, s = sign(Δ)):
    RiseTime      time from the last 10 % crossing before the first 90 % crossing to that
                  90 % crossing (s)
    SettlingTime  the last time |y - y_final| leaves the band settling_band * |Δ| (s)
    SettlingMin   min of y once the response has risen (t >= first 90 % crossing)
    SettlingMax   max of y once the response has risen
    Overshoot     100 * max(0, max_t s*(y - y_final)) / |Δ|        (percent)
    Undershoot    100 * max(0, max_t -s*(y - y_initial)) / |Δ|     (percent)
    Peak          max_t |y - y_initial| (for an LTI step, y_initial = 0: the peak |y|)
    PeakTime      time of Peak (s); inf when the supremum is only approached as t -> inf
                  (a response that creeps up to its final value without overshoot)
Unstable or marginally stable systems (no finite final value) give NaN for every field; a root
with Re(p) >= -STABILITY_TOL * max(1, max|p|) counts as marginal (see strictly_stable).

`lti_stepinfo` is exact (no time-grid limit): the response of a balanced state-space
realization is propagated with the matrix exponential (exact at any t, repeated poles
included), crossings are bracketed on a grid built from the poles and refined with brentq,
extrema by refining dy/dt = 0. `sampled_stepinfo` is for recorded data (linear interpolation).
"""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg
from scipy.optimize import brentq

FIELDS = ('RiseTime', 'SettlingTime', 'SettlingMin', 'SettlingMax',
          'Overshoot', 'Undershoot', 'Peak', 'PeakTime')

# A mode counts as "alive" while e^{Re(p) t} > e^-ALIVE_DECAY: the grid must resolve it.
ALIVE_DECAY = 30.0
# Grid step: at most STEP_FRACTION / |p| for every alive pole (about 25 samples per period of
# an oscillating mode), so no band excursion can hide between two samples unrefined.
STEP_FRACTION = 0.25
MIN_POINTS = 4000
MAX_POINTS = 4_000_000
# Marginal stability: a root counts as in the open left half plane only if
# Re(p) < -STABILITY_TOL * max(1, max_k |p_k|). Roots on the imaginary axis come out of the
# eigenvalue solvers with real parts of round-off size (~1e-16 of the root scale, either sign);
# 1e-9 of the scale is far above that and far below any damping that settles in finite time
# here. Marginally stable loops (a pole at 0, a pair on the axis) are reported NOT stable.
STABILITY_TOL = 1e-9


def strictly_stable(roots) -> np.ndarray:
    """Rows of roots (..., n) all strictly in the left half plane, with the STABILITY_TOL margin.

    An empty root set (a constant polynomial) is not stable. NaN roots are not stable."""
    r = np.asarray(roots, dtype=complex)
    if r.shape[-1] == 0:
        return np.zeros(r.shape[:-1], bool)
    with np.errstate(invalid='ignore'):
        scale = np.maximum(1.0, np.max(np.abs(r), axis=-1, keepdims=True))
        return np.all(r.real < -STABILITY_TOL * scale, axis=-1)


def nan_stepinfo() -> dict:
    return {k: math.nan for k in FIELDS}


def _trim(coeffs) -> np.ndarray:
    c = np.atleast_1d(np.asarray(coeffs, dtype=float)).ravel()
    nz = np.flatnonzero(c != 0.0)
    if nz.size == 0:
        return np.zeros(1)
    return c[nz[0]:]


def _realization(num: np.ndarray, den: np.ndarray):
    """Balanced controllable-canonical (A, B, C, D) of num/den (proper)."""
    num_full_raw, den = num / den[0], den / den[0]
    n = den.size - 1
    num_full = np.concatenate([np.zeros(n + 1 - num_full_raw.size), num_full_raw])
    d = num_full[0]
    # Strictly proper remainder: num - d * den.
    rem = num_full[1:] - d * den[1:]
    A = np.zeros((n, n))
    A[0, :] = -den[1:]
    A[1:, :-1] = np.eye(n - 1)
    B = np.zeros(n)
    B[0] = 1.0
    C = rem.copy()
    # Balancing: a diagonal similarity, improves the conditioning of expm with widely spread poles.
    _, (scale, _perm) = scipy.linalg.matrix_balance(A, permute=False, separate=True)
    A = A * scale[None, :] / scale[:, None]
    B = B / scale
    C = C * scale
    return A, B, C, float(d)


class _StepResponse:
    """Exact unit-step response y(t) = C x(t) + D of x' = A x + B, x(0) = 0."""

    def __init__(self, A, B, C, D):
        n = A.shape[0]
        self.A, self.B, self.C, self.D = A, B, C, D
        self.aug = np.zeros((n + 1, n + 1))
        self.aug[:n, :n] = A
        self.aug[:n, n] = B
        self.n = n
        self.CA = C @ A
        self.CB = float(C @ B)

    def propagate(self, z0: np.ndarray, h: float, steps: int) -> np.ndarray:
        """Augmented states z_k = expm(aug h)^k z0 for k = 0..steps, shape (steps+1, n+1).

        Powers by doubling: log2(steps) matrix products instead of one Python step per sample."""
        phi = scipy.linalg.expm(self.aug * h)
        cols = z0[:, None]
        power = phi
        while cols.shape[1] < steps + 1:
            cols = np.hstack([cols, power @ cols])
            power = power @ power
        return cols[:, :steps + 1].T

    def state_at(self, t0: float, z0: np.ndarray, t: float) -> np.ndarray:
        return scipy.linalg.expm(self.aug * (t - t0)) @ z0

    def y_of(self, z: np.ndarray):
        return z[..., :self.n] @ self.C + self.D * z[..., self.n]

    def ydot_of(self, z: np.ndarray):
        return z[..., :self.n] @ self.CA + self.CB * z[..., self.n]


def _horizon(poles: np.ndarray, residues: np.ndarray, tol: float) -> float:
    """Time T after which sum |r_i| e^{Re(p_i) t} < tol (so the response stays in the band)."""
    sigma = -poles.real
    mag = np.abs(residues)
    def bound(t):
        return float(np.sum(mag * np.exp(-sigma * t)))
    lo, hi = 0.0, 1.0 / sigma.min()
    while bound(hi) > tol:
        lo, hi = hi, hi * 2.0
        if hi > 1e15:
            break
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if bound(mid) > tol:
            lo = mid
        else:
            hi = mid
    return hi


def _time_grid_segments(poles: np.ndarray, horizon: float):
    """[(t_start, h, steps)] covering [0, horizon]: fine while fast modes are alive, coarse after."""
    sigma = -poles.real
    speed = np.abs(poles)
    deaths = np.sort(np.unique(np.minimum(ALIVE_DECAY / sigma, horizon)))
    bounds = [0.0] + [float(t) for t in deaths if 0.0 < t < horizon] + [horizon]
    h_cap = horizon / MIN_POINTS
    segments = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b <= a:
            continue
        alive = sigma * a <= ALIVE_DECAY
        h = h_cap
        if np.any(alive):
            h = min(h, STEP_FRACTION / float(speed[alive].max()))
        steps = max(1, int(math.ceil((b - a) / h)))
        segments.append((a, (b - a) / steps, steps))
    return segments


def _samples_between(segments, u: float, v: float):
    """[(t0, h, count)]: the grid samples a + k h (k < steps) of the segments with u <= t < v."""
    out = []
    for a, h, steps in segments:
        end = a + h * steps
        if end <= u or a >= v:
            continue
        k0 = max(0, int(math.ceil((u - a) / h - 1e-9)))
        k1 = min(steps, int(math.ceil((v - a) / h - 1e-9)))
        if k1 > k0:
            out.append((a + k0 * h, h, k1 - k0))
    return out


def _step_at(segments, u: float) -> float:
    for a, h, steps in segments:
        if a <= u < a + h * steps:
            return h
    return segments[-1][1]


def _propagate_samples(resp, pieces, t_from: float, z_from: np.ndarray):
    """Times and augmented states of the sample pieces, propagated exactly from (t_from, z_from)."""
    times, states = [], []
    t_prev, z_prev = t_from, z_from
    for t0, h, count in pieces:
        z_start = resp.state_at(t_prev, z_prev, t0) if t0 != t_prev else z_prev
        zs = resp.propagate(z_start, h, count - 1) if count > 1 else z_start[None, :]
        times.append(t0 + h * np.arange(count))
        states.append(zs)
        t_prev, z_prev = float(times[-1][-1]), zs[-1]
    if not times:
        return np.empty(0), np.empty((0, z_from.size)), t_from, z_from
    return np.concatenate(times), np.concatenate(states), t_prev, z_prev


WINDOW_POINTS = 250_000      # samples per window of the windowed grid (memory per step)
TAIL_NEGLIGIBLE = 1e-9       # of |Δ|: modes below this are dropped from the tail argument


def _windowed_grid(resp, eigvals, residues, segments, delta: float, band: float):
    """A grid with a gap, for responses whose full grid is too long (a lightly damped mode that
    lives for thousands of seconds). Exact at every sample like the full grid:

    W1 [0, T1]: the head, until the extremes are settled: T1 is past the first 90 % sample and
        either (a) the envelope bound sum |r_k| e^{-sigma_k t} is below every extreme deviation
        found after the rise (nothing later can beat them), or (b) every mode but the slowest
        (pair or real pole) is below TAIL_NEGLIGIBLE |Δ| and a full period of the slowest mode
        has passed since then (a single damped mode's extremes only shrink, period after period).
    W2 [T2, Tb]: the end, ending at the band horizon Tb (bound <= band: inside for good), long
        enough to hold samples outside the band (the last exit, i.e. the settling time).
    Returns (t, Z) with the samples of W1 then W2 then Tb; None if W1 + W2 would exceed
    MAX_POINTS samples (the caller refuses)."""
    n = resp.n
    amp = abs(delta)
    s = 1.0 if delta > 0 else -1.0
    sigma = -eigvals.real
    mag = np.abs(residues)
    bound = lambda t: float(np.sum(mag * np.exp(-sigma * t)))     # noqa: E731
    # (b): the slowest mode group and the time the others fall below TAIL_NEGLIGIBLE |Δ|.
    slow = sigma <= sigma.min() * (1.0 + 1e-6)
    t_tail = math.inf
    if np.any(~slow) and np.count_nonzero(slow) <= 2:
        period = 2.0 * math.pi / max(float(np.max(np.abs(eigvals[slow].imag))), 1e-300) \
            if np.any(np.abs(eigvals[slow].imag) > 0) else 0.0
        t_tail = _horizon(eigvals[~slow], residues[~slow], TAIL_NEGLIGIBLE * amp) + period
    elif np.all(slow) and np.count_nonzero(slow) <= 2:
        period = 2.0 * math.pi / float(np.max(np.abs(eigvals.imag))) if np.any(eigvals.imag != 0) else 0.0
        t_tail = period
    horizon_b = _horizon(eigvals, residues, band)
    z = np.zeros(n + 1)
    z[n] = 1.0
    t1, z1 = 0.0, z
    head_t, head_z = [np.zeros(1)], [z[None, :]]
    used = 1
    while True:
        h = _step_at(segments, t1)
        v = t1 + WINDOW_POINTS * h
        tw, zw, t1, z1 = _propagate_samples(resp, _samples_between(segments, t1 + 0.5 * h, v), t1, z1)
        head_t.append(tw)
        head_z.append(zw)
        used += tw.size
        T = np.concatenate(head_t)
        y = resp.y_of(np.concatenate(head_z))
        risen = np.flatnonzero(s * y >= 0.9 * amp)
        if risen.size:
            err = y[risen[0]:] - (y[0] + delta)
            level = max(min(float(err.max()), float(-err.min()), amp), 1e-7 * amp)
            if bound(t1) <= level or t1 >= t_tail:
                break
        if used > MAX_POINTS or tw.size == 0:
            return None
    t = np.concatenate(head_t)
    Z = np.concatenate(head_z)
    # W2: from Tb backwards until a sample outside the band is held (or W1 is reached).
    span = 4000 * _step_at(segments, horizon_b)
    while True:
        t2 = max(t1, horizon_b - span)
        pieces = _samples_between(segments, t2 + (0.5 * _step_at(segments, t2) if t2 == t1 else 0.0), horizon_b)
        if used + sum(c for _, _, c in pieces) > MAX_POINTS:
            return None
        tw, zw, t_end, z_end = _propagate_samples(resp, pieces, t1, z1)
        yw = resp.y_of(zw)
        if t2 <= t1 or np.any(np.abs(yw - (delta)) > band):
            break
        span *= 4.0
    zb = resp.state_at(t_end, z_end, horizon_b) if tw.size else resp.state_at(t1, z1, horizon_b)
    return (np.concatenate([t, tw, [horizon_b]]), np.concatenate([Z, zw, zb[None, :]]))


def lti_stepinfo(num, den, *, settling_band: float = 0.02) -> dict:
    """Exact stepinfo of the unit step response of num(s)/den(s) (coefficients highest power first).

    Times in s, Overshoot/Undershoot in percent; y_initial = 0 (zero state before the step).
    NaN fields if the system is not asymptotically stable."""
    num = _trim(num)
    den = _trim(den)
    if den.size == 1 or not np.all(np.isfinite(num)) or not np.all(np.isfinite(den)):
        return nan_stepinfo()
    if num.size > den.size:
        raise ValueError('improper transfer function')
    # Cancel exact common factors s^k (zeros and poles at the origin).
    while num.size > 1 and den.size > 1 and num[-1] == 0.0 and den[-1] == 0.0:
        num, den = num[:-1], den[:-1]
    den_monic = den / den[0]
    num = num / den[0]
    if den_monic.size == 1:
        return nan_stepinfo()
    poles = np.roots(den_monic)
    if not bool(strictly_stable(poles)):
        return nan_stepinfo()
    y_final = float(num[-1] / den_monic[-1])
    y_initial = 0.0
    delta = y_final - y_initial
    if delta == 0.0:
        return nan_stepinfo()
    A, B, C, D = _realization(num, den_monic)
    resp = _StepResponse(A, B, C, D)

    # Modal residues of the error e(t) = y - y_final = sum r_i e^{p_i t}: only for the horizon bound
    # (near-repeated poles make them large, which only lengthens the horizon).
    eigvals, V = np.linalg.eig(A)
    try:
        Vinv_B = np.linalg.solve(V, B.astype(complex))
        residues = (C @ V) * Vinv_B / eigvals
    except np.linalg.LinAlgError:
        residues = np.full(eigvals.shape, 1e16 * abs(delta))
    residues = np.where(np.isfinite(residues), residues, 1e16 * abs(delta))
    band = settling_band * abs(delta)
    # Long enough for the band (settling) and for any late overshoot above 1e-7 |Δ|.
    horizon = _horizon(eigvals, residues, min(0.05 * band, 1e-7 * abs(delta))) * 1.05 + 1e-12

    # Grid propagation: the whole grid when it is short enough, else a grid with a gap (the head
    # and the end of a very long response, see _windowed_grid).
    segments = _time_grid_segments(eigvals, horizon)
    total = sum(st for _, _, st in segments)
    if total <= MAX_POINTS:
        times, states = [], []
        z = np.zeros(resp.n + 1)
        z[resp.n] = 1.0
        for a, h, steps in segments:
            zs = resp.propagate(z, h, steps)
            t = a + h * np.arange(steps + 1)
            times.append(t[:-1])
            states.append(zs[:-1])
            z = zs[-1]
        times.append(np.array([horizon]))
        states.append(z[None, :])
        t = np.concatenate(times)
        Z = np.concatenate(states)
    else:
        grid = _windowed_grid(resp, eigvals, residues, segments, delta, band)
        if grid is None:
            raise ValueError(f'step response needs more than {MAX_POINTS} grid points even with the windowed grid '
                             '(two or more lightly damped slow modes); refusing')
        t, Z = grid
    y = resp.y_of(Z)
    ydot = resp.ydot_of(Z)
    s = 1.0 if delta > 0 else -1.0

    def z_at(tq: float) -> np.ndarray:
        k = int(np.searchsorted(t, tq, side='right') - 1)
        k = min(max(k, 0), t.size - 1)
        return resp.state_at(t[k], Z[k], tq)

    def y_at(tq: float) -> float:
        return float(resp.y_of(z_at(tq)))

    def ydot_at(tq: float) -> float:
        return float(resp.ydot_of(z_at(tq)))

    def crossing(level: float, k: int) -> float:
        """Root of y - level in [t_k, t_k+1] (a sign change there)."""
        fa, fb = y[k] - level, y[k + 1] - level
        if fa == 0.0:
            return float(t[k])
        if fb == 0.0:
            return float(t[k + 1])
        return brentq(lambda x: y_at(x) - level, t[k], t[k + 1], xtol=1e-13, rtol=1e-15, maxiter=200)

    # Extrema: strict sign changes of dy/dt between grid points (t = 0 excluded: y starts like t^r).
    sign_change = np.flatnonzero((ydot[:-1] * ydot[1:] < 0.0) | ((ydot[1:] == 0.0) & (np.arange(t.size - 1) > 0)))
    extremum_cache: dict[int, tuple[float, float]] = {}

    def extremum(k: int) -> tuple[float, float]:
        if k not in extremum_cache:
            if ydot[k + 1] == 0.0:
                te = float(t[k + 1])
            else:
                te = brentq(ydot_at, t[k], t[k + 1], xtol=1e-13, rtol=1e-15, maxiter=200)
            extremum_cache[k] = (te, y_at(te))
        return extremum_cache[k]

    def refine_candidates(values_ok, k_min: int = 0, k_max: int | None = None) -> list[tuple[float, float]]:
        """Refined extrema in the intervals k_min <= k < k_max whose grid end values satisfy
        values_ok(ya, yb)."""
        out = []
        hi = sign_change.size if k_max is None else np.searchsorted(sign_change, k_max)
        for k in sign_change[np.searchsorted(sign_change, k_min):hi]:
            if values_ok(y[k], y[k + 1]):
                out.append(extremum(int(k)))
        return out

    dev = s * (y - y_initial)          # progress towards the final value, >= 0 means "right way"
    err = y - y_final
    amp = abs(delta)
    # A grid point is within 1 - cos(0.125) < 0.8 % of an oscillation's amplitude of the true
    # extremum (phase step <= 0.25 rad); a margin of 2 % of the largest deviation |y - y_final|
    # (or of |Δ|) makes the refinement consider every extremum that could be the true one.
    margin = 0.02 * max(amp, float(np.max(np.abs(y - y_final))))

    # --- rise time -------------------------------------------------------------------------
    hi_level = y_initial + s * 0.9 * amp
    lo_level = y_initial + s * 0.1 * amp
    k_hi = np.flatnonzero(dev >= 0.9 * amp)
    t_hi = math.nan
    if k_hi.size:
        k90 = int(k_hi[0])
        # A graze of the 90 % level before the first grid point above it?
        early = [e for e in refine_candidates(lambda a, b: max(s * a, s * b) >= 0.9 * amp - margin, k_max=k90)
                 if e[0] < t[k90] and s * e[1] >= 0.9 * amp]
        if early:
            te = min(early)[0]
            kk = int(np.searchsorted(t, te, side='right') - 1)
            t_hi = brentq(lambda x: y_at(x) - hi_level, t[kk], te, xtol=1e-13, rtol=1e-15) \
                if y[kk] != hi_level else float(t[kk])
        else:
            t_hi = crossing(hi_level, k90 - 1) if k90 > 0 else float(t[0])
    t_lo = math.nan
    if math.isfinite(t_hi):
        below = np.flatnonzero((dev[:-1] < 0.1 * amp) & (t[:-1] < t_hi))
        if below.size:
            k10 = int(below[-1])
            # The last sample below 10 % before t_hi; its crossing lies in [t_k10, t_k10+1] unless
            # t_hi itself is in that interval (then the crossing is before t_hi there).
            right = min(float(t[k10 + 1]), t_hi)
            fa = y[k10] - lo_level
            fb = y_at(right) - lo_level
            if fa * fb <= 0.0:
                t_lo = brentq(lambda x: y_at(x) - lo_level, t[k10], right, xtol=1e-13, rtol=1e-15) \
                    if fa != 0.0 else float(t[k10])
            else:
                t_lo = float(t[k10])
        else:
            t_lo = float(t[0])
    rise = t_hi - t_lo if math.isfinite(t_hi) else math.nan

    # --- settling time ---------------------------------------------------------------------
    outside = np.flatnonzero(np.abs(err) > band)
    k_out = int(outside[-1]) if outside.size else -1
    t_out, y_out = (float(t[k_out]), float(y[k_out])) if k_out >= 0 else (0.0, float(y[0]))
    # Excursions beyond the band between samples after the last sample outside it.
    for te, ye in refine_candidates(lambda a, b: max(abs(a - y_final), abs(b - y_final)) > 0.9 * band,
                                    k_min=max(k_out, 0)):
        if te > t_out and abs(ye - y_final) > band:
            t_out, y_out = te, ye
    if k_out < 0 and t_out == 0.0 and abs(y_out - y_final) <= band:
        settling = 0.0
    else:
        edge = y_final + band * (1.0 if y_out > y_final else -1.0)
        kk = int(np.searchsorted(t, t_out, side='right') - 1)
        right = float(t[min(kk + 1, t.size - 1)])
        settling = brentq(lambda x: y_at(x) - edge, t_out, right, xtol=1e-13, rtol=1e-15, maxiter=200)

    # --- extremes --------------------------------------------------------------------------
    # Peak of |y - y_initial|, overshoot (max of s*err), undershoot (min of dev).
    abs_dev = np.abs(y - y_initial)
    peak_grid = float(abs_dev.max())
    peaks = refine_candidates(lambda a, b: max(abs(a - y_initial), abs(b - y_initial)) >= peak_grid - margin)
    best_peak, best_peak_t = abs(delta), math.inf   # the limit, approached as t -> inf
    for te, ye in peaks:
        if abs(ye - y_initial) > best_peak:
            best_peak, best_peak_t = abs(ye - y_initial), te
    if peak_grid > best_peak:     # cannot happen for an exact extremum, except at t = horizon
        k = int(abs_dev.argmax())
        best_peak, best_peak_t = peak_grid, float(t[k])
    # Overshoot: the max of s*(y - y_initial) over the grid and the refined extrema near the top.
    max_sdev = max([float(dev.max())] + [s * (ye - y_initial) for _, ye in peaks])
    overshoot = 100.0 * max(0.0, max_sdev - amp) / amp
    min_grid = float(dev.min())
    unders = refine_candidates(lambda a, b: min(s * (a - y_initial), s * (b - y_initial)) <= min_grid + margin)
    min_dev = min([min_grid] + [s * (ye - y_initial) for _, ye in unders])
    undershoot = 100.0 * max(0.0, -min_dev) / amp

    # --- settling min/max (after the rise) -------------------------------------------------
    if math.isfinite(t_hi):
        after = t >= t_hi
        cand_y = [hi_level, y_final] + list(y[after])
        grid_after = y[after]
        lo_g, hi_g = float(grid_after.min()), float(grid_after.max())
        for te, ye in refine_candidates(lambda a, b: min(a, b) <= lo_g + margin or max(a, b) >= hi_g - margin):
            if te >= t_hi:
                cand_y.append(ye)
        settling_min, settling_max = float(min(cand_y)), float(max(cand_y))
    else:
        settling_min = settling_max = math.nan

    return {
        'RiseTime': float(rise),
        'SettlingTime': float(settling),
        'SettlingMin': settling_min,
        'SettlingMax': settling_max,
        'Overshoot': float(overshoot),
        'Undershoot': float(undershoot),
        'Peak': float(best_peak),
        'PeakTime': float(best_peak_t),
    }


def sampled_stepinfo(t, y, *, y_final=None, y_initial=None, settling_band: float = 0.02) -> dict:
    """stepinfo of recorded data y(t) (any units; times in s), crossings by linear interpolation.

    y_final defaults to the mean of the last 1 % of the samples (at least the last sample);
    y_initial defaults to y[0]. SettlingTime is NaN if the data end outside the band, RiseTime
    NaN if they never reach 90 %."""
    t = np.asarray(t, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if t.size != y.size or t.size < 2:
        raise ValueError('t and y must have the same length (>= 2)')
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        return nan_stepinfo()
    if y_final is None:
        tail = max(1, int(round(0.01 * y.size)))
        y_final = float(np.mean(y[-tail:]))
    if y_initial is None:
        y_initial = float(y[0])
    delta = float(y_final) - float(y_initial)
    if delta == 0.0:
        return nan_stepinfo()
    s = 1.0 if delta > 0 else -1.0
    amp = abs(delta)
    dev = s * (y - y_initial)

    def interp(k: int, level_dev: float) -> float:
        """Time where dev crosses level_dev between samples k and k+1."""
        a, b = dev[k], dev[k + 1]
        if b == a:
            return float(t[k + 1])
        return float(t[k] + (level_dev - a) * (t[k + 1] - t[k]) / (b - a))

    k_hi = np.flatnonzero(dev >= 0.9 * amp)
    if k_hi.size:
        k90 = int(k_hi[0])
        t_hi = interp(k90 - 1, 0.9 * amp) if k90 > 0 else float(t[0])
        below = np.flatnonzero(dev[:k90] < 0.1 * amp)
        if below.size:
            k10 = int(below[-1])
            t_lo = interp(k10, 0.1 * amp)
        else:
            t_lo = float(t[0])
        rise = t_hi - t_lo
        after = slice(k90, None)
        settling_min, settling_max = float(np.min(y[after])), float(np.max(y[after]))
    else:
        rise = settling_min = settling_max = math.nan

    err = np.abs(y - y_final)
    band = settling_band * amp
    outside = np.flatnonzero(err > band)
    if not outside.size:
        settling = float(t[0])
    elif outside[-1] == y.size - 1:
        settling = math.nan
    else:
        k = int(outside[-1])
        a, b = err[k], err[k + 1]
        settling = float(t[k] + (a - band) * (t[k + 1] - t[k]) / (a - b)) if a != b else float(t[k + 1])

    overshoot = 100.0 * max(0.0, float(np.max(s * (y - y_final)))) / amp
    undershoot = 100.0 * max(0.0, float(np.max(-dev))) / amp
    abs_dev = np.abs(y - y_initial)
    kp = int(np.argmax(abs_dev))
    return {
        'RiseTime': float(rise),
        'SettlingTime': float(settling),
        'SettlingMin': settling_min,
        'SettlingMax': settling_max,
        'Overshoot': overshoot,
        'Undershoot': undershoot,
        'Peak': float(abs_dev[kp]),
        'PeakTime': float(t[kp]),
    }
