"""A bracketed root of a scalar function, for the rig's end-stop events, in plain Python.

    brent_root(f, a, b, xtol): x in [a, b] with f(x) = 0 to within xtol, for f(a), f(b) of
    opposite signs: Brent's method (R. P. Brent, "Algorithms for Minimization without
    Derivatives", 1973, ch. 4; the ZEROIN form of Forsythe, Malcolm and Moler, 1977): inverse
    quadratic or secant steps while they shrink the bracket fast enough, bisection otherwise, so
    it converges superlinearly on smooth functions and never worse than bisection.

Why not scipy.optimize.brentq, which the offline stepinfo uses: importing scipy.optimize costs
the plant node ~0.45 s, and a realtime plant cannot meet a cart's first end-stop event with that
import still to do (a stall of ~0.1 s of samples), so sample 0 used to wait for it. The rig calls
this a few times per event on functions of its exact solution (tests/test_root_finding.py
checks it against brentq and closed forms).
"""
from __future__ import annotations

import math
import sys

_EPS = sys.float_info.epsilon


def brent_root(f, a: float, b: float, xtol: float, maxiter: int = 100) -> float:
    """A root of f in [a, b] to within xtol + 4 eps |x| (f(a) and f(b) of opposite signs or zero)."""
    a, b = float(a), float(b)
    fa, fb = f(a), f(b)
    if fa == 0.0:
        return a
    if fb == 0.0:
        return b
    if (fa > 0.0) == (fb > 0.0):
        raise ValueError(f'f(a) and f(b) must have opposite signs, got f({a!r}) = {fa!r}, f({b!r}) = {fb!r}')
    if not (math.isfinite(xtol) and xtol > 0.0):
        raise ValueError(f'xtol must be > 0, got {xtol!r}')
    c, fc = a, fa
    step = last_step = b - a
    for _ in range(maxiter):
        if (fb > 0.0) == (fc > 0.0):
            # Keep the root between b and c: c takes the last point of the other sign.
            c, fc = a, fa
            step = last_step = b - a
        if abs(fc) < abs(fb):
            # b is the best estimate so far.
            a, b, c = b, c, b
            fa, fb, fc = fb, fc, fb
        tol = 2.0 * _EPS * abs(b) + 0.5 * xtol
        half = 0.5 * (c - b)
        if abs(half) <= tol or fb == 0.0:
            return b
        if abs(last_step) >= tol and abs(fa) > abs(fb):
            s = fb / fa
            if a == c:
                # Secant through a and b.
                p, q = 2.0 * half * s, 1.0 - s
            else:
                # Inverse quadratic interpolation through a, b and c.
                q, r = fa / fc, fb / fc
                p = s * (2.0 * half * q * (q - r) - (b - a) * (r - 1.0))
                q = (q - 1.0) * (r - 1.0) * (s - 1.0)
            if p > 0.0:
                q = -q
            else:
                p = -p
            # Take the interpolated step only if it stays well inside the bracket and shrinks
            # faster than the step before last; else bisect.
            if 2.0 * p < min(3.0 * half * q - abs(tol * q), abs(last_step * q)):
                last_step, step = step, p / q
            else:
                step = last_step = half
        else:
            step = last_step = half
        a, fa = b, fb
        b += step if abs(step) > tol else math.copysign(tol, half)
        fb = f(b)
    raise RuntimeError(f'brent_root: no root to within {xtol:g} after {maxiter} evaluations')
