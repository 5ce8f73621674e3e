"""The PD loop around G1 under unity feedback: closed-loop TF, poles, stability, SSE, stepinfo.

PD forms (tau is the derivative filter time constant, s):
    'filtered-derivative'  C(s) = Kp + Kd s/(tau s + 1) = ((Kp tau + Kd) s + Kp)/(tau s + 1)
    'filtered-pd'          C(s) = (Kp + Kd s)/(tau s + 1)
Kp in V/m, Kd in V*s/m. Closed loop T = C G1/(1 + C G1), characteristic polynomial
Cd*Gd + Cn*Gn.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .stepinfo import lti_stepinfo, nan_stepinfo, strictly_stable

PD_FORMS = ('filtered-derivative', 'filtered-pd')
DEFAULT_TAU = 0.005          # s, the seed's 1/200 s filter
# The seed's requirements on the passive cart's step response.
SPEC_SETTLING_TIME = 5.0     # s
SPEC_OVERSHOOT = 10.0        # percent
SPEC_SSE = 0.05              # fraction of the step


def controller_coefficients(kp: float, kd: float, tau: float = DEFAULT_TAU,
                            form: str = 'filtered-derivative') -> tuple[np.ndarray, np.ndarray]:
    """(num, den) of C(s), highest power first."""
    if form not in PD_FORMS:
        raise ValueError(f'unknown PD form {form!r} (choose from {", ".join(PD_FORMS)})')
    if not (math.isfinite(tau) and tau >= 0.0):
        raise ValueError(f'tau must be a finite number >= 0, got {tau}')
    if form == 'filtered-derivative':
        num = np.array([kp * tau + kd, kp], dtype=float)
    else:
        num = np.array([kd, kp], dtype=float)
    den = np.array([tau, 1.0], dtype=float)
    return num, den


def _poly_add(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = max(a.size, b.size)
    return np.concatenate([np.zeros(n - a.size), a]) + np.concatenate([np.zeros(n - b.size), b])


def _trim(c: np.ndarray) -> np.ndarray:
    nz = np.flatnonzero(c != 0.0)
    return c[nz[0]:] if nz.size else np.zeros(1)


def spec_checks(stable: bool, info: dict, sse: float) -> dict:
    """{"settling": Ts < 5 s, "overshoot": OS < 10 %, "sse": |sse| < 0.05}; all False if unstable."""
    if not stable:
        return {'settling': False, 'overshoot': False, 'sse': False}
    ts, os_ = info['SettlingTime'], info['Overshoot']
    return {'settling': bool(math.isfinite(ts) and ts < SPEC_SETTLING_TIME),
            'overshoot': bool(math.isfinite(os_) and os_ < SPEC_OVERSHOOT),
            'sse': bool(math.isfinite(sse) and abs(sse) < SPEC_SSE)}


@dataclass
class ClosedLoop:
    kp: float
    kd: float
    tau: float
    form: str
    num: np.ndarray              # closed-loop numerator Cn*Gn, highest power first
    den: np.ndarray              # characteristic polynomial Cd*Gd + Cn*Gn (= closed-loop den)
    poles: np.ndarray            # roots of den (complex)
    stable: bool                 # every pole strictly in the left half plane (stepinfo.STABILITY_TOL)
    sse: float                   # unit-step steady-state error 1 - T(0) (final value theorem); NaN if unstable
    stepinfo: dict = field(default_factory=nan_stepinfo)
    meets_spec: dict = field(default_factory=dict)

    @property
    def characteristic_polynomial(self) -> np.ndarray:
        return self.den

    @property
    def tf(self):
        """The closed loop as a python-control TransferFunction."""
        import control
        return control.tf(self.num, self.den)

    @property
    def feasible(self) -> bool:
        return bool(self.stable and all(self.meets_spec.values()))


def closed_loop(plant_num, plant_den, kp: float, kd: float, tau: float = DEFAULT_TAU,
                form: str = 'filtered-derivative', with_stepinfo: bool = True) -> ClosedLoop:
    """Closed loop of G1 = plant_num/plant_den with the PD under unity feedback."""
    gn = _trim(np.asarray(plant_num, dtype=float))
    gd = _trim(np.asarray(plant_den, dtype=float))
    cn, cd = controller_coefficients(kp, kd, tau, form)
    cn, cd = _trim(cn), _trim(cd)
    open_num = np.polymul(cn, gn)
    open_den = np.polymul(cd, gd)
    char = _trim(_poly_add(open_den, open_num))
    num = _trim(open_num)
    poles = np.roots(char) if char.size > 1 else np.array([], dtype=complex)
    stable = bool(char.size > 1 and strictly_stable(poles))
    if stable:
        # Final value theorem, unit step: e_ss = lim_{s->0} (1 - T(s)) = open_den(0)/char(0).
        sse = float(open_den[-1] / char[-1])
        info = lti_stepinfo(num, char) if with_stepinfo else nan_stepinfo()
    else:
        sse = math.nan
        info = nan_stepinfo()
    return ClosedLoop(kp=float(kp), kd=float(kd), tau=float(tau), form=form, num=num, den=char,
                      poles=poles, stable=stable, sse=sse, stepinfo=info,
                      meets_spec=spec_checks(stable, info, sse) if with_stepinfo else {})
