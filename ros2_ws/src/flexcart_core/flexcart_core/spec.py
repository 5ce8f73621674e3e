"""The spec: the seed's requirements on the passive cart's step response, and the one SSE definition.

    SettlingTime < SPEC_SETTLING_TIME (2 % band), Overshoot < SPEC_OVERSHOOT, |SSE| < SPEC_SSE.

SSE is signed, a fraction of the step: (reference - final value) / (reference - initial value),
positive when the cart stops short of the target. The closed loop's e_ss = 1 - T(0) (final value
theorem) is the same quantity for the unit step. The requirement bounds its magnitude.
"""
from __future__ import annotations

import math

import numpy as np

SPEC_SETTLING_TIME = 5.0     # s
SPEC_OVERSHOOT = 10.0        # percent
SPEC_SSE = 0.05              # fraction of the step (magnitude)
SPEC_KEYS = ('settling', 'overshoot', 'sse')


def steady_state_error(reference: float, final: float, initial: float = 0.0) -> float:
    """(reference - final) / (reference - initial): signed, a fraction of the step; NaN for no step."""
    if reference == initial:
        return math.nan
    return (reference - final) / (reference - initial)


def spec_checks(stable: bool, info: dict, sse: float) -> dict:
    """{"settling": Ts < 5 s, "overshoot": OS < 10 %, "sse": |sse| < 0.05}; all False if unstable."""
    if not stable:
        return {k: False for k in SPEC_KEYS}
    ts, os_ = info['SettlingTime'], info['Overshoot']
    return {'settling': bool(math.isfinite(ts) and ts < SPEC_SETTLING_TIME),
            'overshoot': bool(math.isfinite(os_) and os_ < SPEC_OVERSHOOT),
            'sse': bool(math.isfinite(sse) and abs(sse) < SPEC_SSE)}


def meets_spec(stable: bool, info: dict, sse: float) -> bool:
    """Every requirement of spec_checks holds."""
    return all(spec_checks(stable, info, sse).values())


def spec_masks(stable: np.ndarray, settling_time: np.ndarray, overshoot: np.ndarray, sse: np.ndarray) -> dict:
    """spec_checks over arrays (NaN fails): {"settling", "overshoot", "sse"} boolean masks, each
    already and-ed with `stable`."""
    with np.errstate(invalid='ignore'):
        return {'settling': stable & (settling_time < SPEC_SETTLING_TIME),
                'overshoot': stable & (overshoot < SPEC_OVERSHOOT),
                'sse': stable & (np.abs(np.nan_to_num(sse, nan=np.inf)) < SPEC_SSE)}


def feasible_mask(stable, settling_time, overshoot, sse) -> np.ndarray:
    """Stable and meeting every requirement (arrays)."""
    m = spec_masks(stable, settling_time, overshoot, sse)
    return m['settling'] & m['overshoot'] & m['sse']


def requirements() -> dict:
    """The requirements as JSON-ready bounds."""
    return {'settling_time_lt': SPEC_SETTLING_TIME, 'overshoot_lt': SPEC_OVERSHOOT, 'abs_sse_lt': SPEC_SSE}
