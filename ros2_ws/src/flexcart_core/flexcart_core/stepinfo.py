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
included; stepgrid.py), crossings are bracketed on a grid built from the poles and refined with
brentq, extrema by refining dy/dt = 0. `sampled_stepinfo` is for recorded data (linear interpolation).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq

from .stepgrid import StepResponse, envelope_horizon, modal_residues, realization, response_grid

FIELDS = ('RiseTime', 'SettlingTime', 'SettlingMin', 'SettlingMax',
          'Overshoot', 'Undershoot', 'Peak', 'PeakTime')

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


def lti_stepinfo(num, den, *, settling_band: float = 0.02) -> dict:
    """Exact stepinfo of the unit step response of num(s)/den(s) (coefficients highest power first).

    Times in s, Overshoot/Undershoot in percent; y_initial = 0 (zero state before the step).
    NaN fields if the system is not asymptotically stable."""
    system = _stable_system(num, den)
    if system is None:
        return nan_stepinfo()
    num, den_monic = system
    y_final = float(num[-1] / den_monic[-1])
    delta = y_final - 0.0
    if delta == 0.0:
        return nan_stepinfo()
    A, B, C, D = realization(num, den_monic)
    resp = StepResponse(A, B, C, D)
    eigvals, residues = modal_residues(A, B, C, delta)
    band = settling_band * abs(delta)
    # Long enough for the band (settling) and for any late overshoot above 1e-7 |Δ|.
    horizon = envelope_horizon(eigvals, residues, min(0.05 * band, 1e-7 * abs(delta))) * 1.05 + 1e-12
    t, Z = response_grid(resp, eigvals, residues, horizon, delta, band)
    g = _GridResponse(resp, t, Z, y_final, delta)
    t_lo, t_hi = g.rise_interval()
    rise = t_hi - t_lo if math.isfinite(t_hi) else math.nan
    settling = g.settling_time(band)
    best_peak, best_peak_t, overshoot, undershoot = g.extremes()
    settling_min, settling_max = g.settling_range(t_hi)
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


def _stable_system(num, den):
    """(num, monic den) of num/den with common factors s^k cancelled, scaled by den's leading
    coefficient; None if the system is constant, not finite or not asymptotically stable."""
    num = _trim(num)
    den = _trim(den)
    if den.size == 1 or not np.all(np.isfinite(num)) or not np.all(np.isfinite(den)):
        return None
    if num.size > den.size:
        raise ValueError('improper transfer function')
    # Cancel exact common factors s^k (zeros and poles at the origin).
    while num.size > 1 and den.size > 1 and num[-1] == 0.0 and den[-1] == 0.0:
        num, den = num[:-1], den[:-1]
    den_monic = den / den[0]
    num = num / den[0]
    if den_monic.size == 1:
        return None
    poles = np.roots(den_monic)
    if not bool(strictly_stable(poles)):
        return None
    return num, den_monic


class _GridResponse:
    """The step response on its grid (t, Z) with exact evaluation between grid points: crossings by
    brentq on y, extrema by brentq on dy/dt. y_initial = 0."""

    def __init__(self, resp, t, Z, y_final: float, delta: float):
        self.resp, self.t, self.Z = resp, t, Z
        self.y = resp.y_of(Z)
        self.ydot = resp.ydot_of(Z)
        self.y_final, self.y_initial, self.delta = y_final, 0.0, delta
        self.s = s = 1.0 if delta > 0 else -1.0
        self.amp = amp = abs(delta)
        self.dev = s * (self.y - self.y_initial)   # progress towards the final value, >= 0 means "right way"
        self.err = self.y - y_final
        # A grid point is within 1 - cos(0.125) < 0.8 % of an oscillation's amplitude of the true
        # extremum (phase step <= 0.25 rad); a margin of 2 % of the largest deviation |y - y_final|
        # (or of |Δ|) makes the refinement consider every extremum that could be the true one.
        self.margin = 0.02 * max(amp, float(np.max(np.abs(self.y - y_final))))
        self.hi_level = self.y_initial + s * 0.9 * amp
        self.lo_level = self.y_initial + s * 0.1 * amp
        # Extrema: strict sign changes of dy/dt between grid points (t = 0 excluded: y starts like t^r).
        ydot = self.ydot
        self.sign_change = np.flatnonzero((ydot[:-1] * ydot[1:] < 0.0)
                                          | ((ydot[1:] == 0.0) & (np.arange(t.size - 1) > 0)))
        self._extrema: dict[int, tuple[float, float]] = {}

    def z_at(self, tq: float) -> np.ndarray:
        t = self.t
        k = int(np.searchsorted(t, tq, side='right') - 1)
        k = min(max(k, 0), t.size - 1)
        return self.resp.state_at(t[k], self.Z[k], tq)

    def y_at(self, tq: float) -> float:
        return float(self.resp.y_of(self.z_at(tq)))

    def ydot_at(self, tq: float) -> float:
        return float(self.resp.ydot_of(self.z_at(tq)))

    def crossing(self, level: float, k: int) -> float:
        """Root of y - level in [t_k, t_k+1] (a sign change there)."""
        t, y = self.t, self.y
        fa, fb = y[k] - level, y[k + 1] - level
        if fa == 0.0:
            return float(t[k])
        if fb == 0.0:
            return float(t[k + 1])
        return brentq(lambda x: self.y_at(x) - level, t[k], t[k + 1], xtol=1e-13, rtol=1e-15, maxiter=200)

    def extremum(self, k: int) -> tuple[float, float]:
        """(time, value) of the extremum in [t_k, t_k+1] (refined once, then cached)."""
        if k not in self._extrema:
            if self.ydot[k + 1] == 0.0:
                te = float(self.t[k + 1])
            else:
                te = brentq(self.ydot_at, self.t[k], self.t[k + 1], xtol=1e-13, rtol=1e-15, maxiter=200)
            self._extrema[k] = (te, self.y_at(te))
        return self._extrema[k]

    def refine_candidates(self, values_ok, k_min: int = 0, k_max: int | None = None) -> list[tuple[float, float]]:
        """Refined extrema in the intervals k_min <= k < k_max whose grid end values satisfy
        values_ok(ya, yb)."""
        out = []
        sign_change, y = self.sign_change, self.y
        hi = sign_change.size if k_max is None else np.searchsorted(sign_change, k_max)
        for k in sign_change[np.searchsorted(sign_change, k_min):hi]:
            if values_ok(y[k], y[k + 1]):
                out.append(self.extremum(int(k)))
        return out

    def rise_interval(self) -> tuple[float, float]:
        """(t_lo, t_hi): the last 10 % crossing before the first 90 % crossing, and that crossing
        (NaN if the response never reaches 90 %)."""
        t, y, s, amp, dev = self.t, self.y, self.s, self.amp, self.dev
        hi_level, lo_level = self.hi_level, self.lo_level
        k_hi = np.flatnonzero(dev >= 0.9 * amp)
        t_hi = math.nan
        if k_hi.size:
            k90 = int(k_hi[0])
            # A graze of the 90 % level before the first grid point above it?
            early = [e for e in self.refine_candidates(lambda a, b: max(s * a, s * b) >= 0.9 * amp - self.margin,
                                                       k_max=k90)
                     if e[0] < t[k90] and s * e[1] >= 0.9 * amp]
            if early:
                te = min(early)[0]
                kk = int(np.searchsorted(t, te, side='right') - 1)
                t_hi = brentq(lambda x: self.y_at(x) - hi_level, t[kk], te, xtol=1e-13, rtol=1e-15) \
                    if y[kk] != hi_level else float(t[kk])
            else:
                t_hi = self.crossing(hi_level, k90 - 1) if k90 > 0 else float(t[0])
        t_lo = math.nan
        if math.isfinite(t_hi):
            below = np.flatnonzero((dev[:-1] < 0.1 * amp) & (t[:-1] < t_hi))
            if below.size:
                k10 = int(below[-1])
                # The last sample below 10 % before t_hi; its crossing lies in [t_k10, t_k10+1] unless
                # t_hi itself is in that interval (then the crossing is before t_hi there).
                right = min(float(t[k10 + 1]), t_hi)
                fa = y[k10] - lo_level
                fb = self.y_at(right) - lo_level
                if fa * fb <= 0.0:
                    t_lo = brentq(lambda x: self.y_at(x) - lo_level, t[k10], right, xtol=1e-13, rtol=1e-15) \
                        if fa != 0.0 else float(t[k10])
                else:
                    t_lo = float(t[k10])
            else:
                t_lo = float(t[0])
        return t_lo, t_hi

    def settling_time(self, band: float) -> float:
        """The last time |y - y_final| leaves the band (0 if it never is outside)."""
        t, y, y_final = self.t, self.y, self.y_final
        outside = np.flatnonzero(np.abs(self.err) > band)
        k_out = int(outside[-1]) if outside.size else -1
        t_out, y_out = (float(t[k_out]), float(y[k_out])) if k_out >= 0 else (0.0, float(y[0]))
        # Excursions beyond the band between samples after the last sample outside it.
        for te, ye in self.refine_candidates(lambda a, b: max(abs(a - y_final), abs(b - y_final)) > 0.9 * band,
                                             k_min=max(k_out, 0)):
            if te > t_out and abs(ye - y_final) > band:
                t_out, y_out = te, ye
        if k_out < 0 and t_out == 0.0 and abs(y_out - y_final) <= band:
            return 0.0
        edge = y_final + band * (1.0 if y_out > y_final else -1.0)
        kk = int(np.searchsorted(t, t_out, side='right') - 1)
        right = float(t[min(kk + 1, t.size - 1)])
        return brentq(lambda x: self.y_at(x) - edge, t_out, right, xtol=1e-13, rtol=1e-15, maxiter=200)

    def extremes(self) -> tuple[float, float, float, float]:
        """(Peak, PeakTime, Overshoot, Undershoot): peak of |y - y_initial|, overshoot (max of s*err),
        undershoot (min of dev)."""
        t, y, y_initial, s, amp, margin = self.t, self.y, self.y_initial, self.s, self.amp, self.margin
        abs_dev = np.abs(y - y_initial)
        peak_grid = float(abs_dev.max())
        peaks = self.refine_candidates(lambda a, b: max(abs(a - y_initial), abs(b - y_initial)) >= peak_grid - margin)
        best_peak, best_peak_t = abs(self.delta), math.inf   # the limit, approached as t -> inf
        for te, ye in peaks:
            if abs(ye - y_initial) > best_peak:
                best_peak, best_peak_t = abs(ye - y_initial), te
        if peak_grid > best_peak:     # cannot happen for an exact extremum, except at t = horizon
            k = int(abs_dev.argmax())
            best_peak, best_peak_t = peak_grid, float(t[k])
        # Overshoot: the max of s*(y - y_initial) over the grid and the refined extrema near the top.
        max_sdev = max([float(self.dev.max())] + [s * (ye - y_initial) for _, ye in peaks])
        overshoot = 100.0 * max(0.0, max_sdev - amp) / amp
        min_grid = float(self.dev.min())
        unders = self.refine_candidates(lambda a, b: min(s * (a - y_initial), s * (b - y_initial)) <= min_grid + margin)
        min_dev = min([min_grid] + [s * (ye - y_initial) for _, ye in unders])
        undershoot = 100.0 * max(0.0, -min_dev) / amp
        return best_peak, best_peak_t, overshoot, undershoot

    def settling_range(self, t_hi: float) -> tuple[float, float]:
        """(SettlingMin, SettlingMax): the extremes of y once risen (t >= t_hi); NaN if never risen."""
        if not math.isfinite(t_hi):
            return math.nan, math.nan
        y, margin = self.y, self.margin
        after = self.t >= t_hi
        cand_y = [self.hi_level, self.y_final] + list(y[after])
        grid_after = y[after]
        lo_g, hi_g = float(grid_after.min()), float(grid_after.max())
        for te, ye in self.refine_candidates(lambda a, b: min(a, b) <= lo_g + margin or max(a, b) >= hi_g - margin):
            if te >= t_hi:
                cand_y.append(ye)
        return float(min(cand_y)), float(max(cand_y))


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
