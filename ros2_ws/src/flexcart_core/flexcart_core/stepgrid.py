"""The exact unit-step response of a stable LTI system on a time grid (for stepinfo.lti_stepinfo).

A balanced controllable-canonical realization is propagated with the matrix exponential (exact at
any t, repeated poles included) on a grid built from the poles: fine while fast modes are alive,
coarse after; responses too long for a full grid get a grid with a gap (windowed_grid).
"""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg

# A mode counts as "alive" while e^{Re(p) t} > e^-ALIVE_DECAY: the grid must resolve it.
ALIVE_DECAY = 30.0
# Grid step: at most STEP_FRACTION / |p| for every alive pole (about 25 samples per period of
# an oscillating mode), so no band excursion can hide between two samples unrefined.
STEP_FRACTION = 0.25
MIN_POINTS = 4000
MAX_POINTS = 4_000_000


def realization(num: np.ndarray, den: np.ndarray):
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


class StepResponse:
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


def envelope_horizon(poles: np.ndarray, residues: np.ndarray, tol: float) -> float:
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


def time_grid_segments(poles: np.ndarray, horizon: float):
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


def windowed_grid(resp, eigvals, residues, segments, delta: float, band: float):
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
        t_tail = envelope_horizon(eigvals[~slow], residues[~slow], TAIL_NEGLIGIBLE * amp) + period
    elif np.all(slow) and np.count_nonzero(slow) <= 2:
        period = 2.0 * math.pi / float(np.max(np.abs(eigvals.imag))) if np.any(eigvals.imag != 0) else 0.0
        t_tail = period
    horizon_b = envelope_horizon(eigvals, residues, band)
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


def modal_residues(A, B, C, delta: float):
    """Eigenvalues of A and the modal residues of the error e(t) = y - y_final = sum r_i e^{p_i t}:
    only for the horizon bound (near-repeated poles make them large, which only lengthens it)."""
    eigvals, V = np.linalg.eig(A)
    try:
        Vinv_B = np.linalg.solve(V, B.astype(complex))
        residues = (C @ V) * Vinv_B / eigvals
    except np.linalg.LinAlgError:
        residues = np.full(eigvals.shape, 1e16 * abs(delta))
    residues = np.where(np.isfinite(residues), residues, 1e16 * abs(delta))
    return eigvals, residues


def response_grid(resp, eigvals, residues, horizon: float, delta: float, band: float):
    """(t, Z): grid times and exact augmented states on [0, horizon]: the whole grid when it is short
    enough, else a grid with a gap (the head and the end of a very long response, windowed_grid)."""
    segments = time_grid_segments(eigvals, horizon)
    total = sum(st for _, _, st in segments)
    if total > MAX_POINTS:
        grid = windowed_grid(resp, eigvals, residues, segments, delta, band)
        if grid is None:
            raise ValueError(f'step response needs more than {MAX_POINTS} grid points even with the windowed grid '
                             '(two or more lightly damped slow modes); refusing')
        return grid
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
    return np.concatenate(times), np.concatenate(states)

