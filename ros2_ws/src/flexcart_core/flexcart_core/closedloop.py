"""The PD loop around G1 under unity feedback: closed-loop TF, poles, stability, SSE, stepinfo.

C(s) = Cn/Cd is pd.controller_coefficients (the PD forms, tau the derivative filter time
constant, s; Kp in V/m, Kd in V*s/m). Closed loop T = C G1/(1 + C G1), characteristic polynomial
Cd*Gd + Cn*Gn; the spec (spec.py) is judged on its exact stepinfo and SSE.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .pd import DEFAULT_TAU, controller_coefficients
from .spec import spec_checks
from .stepinfo import lti_stepinfo, nan_stepinfo, strictly_stable


def _poly_add(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = max(a.size, b.size)
    return np.concatenate([np.zeros(n - a.size), a]) + np.concatenate([np.zeros(n - b.size), b])


def _trim(c: np.ndarray) -> np.ndarray:
    nz = np.flatnonzero(c != 0.0)
    return c[nz[0]:] if nz.size else np.zeros(1)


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
    with np.errstate(over='ignore'):
        # np.roots divides by the leading coefficient; the gains' terms must survive that too.
        monic = char / char[0]
    if not (np.all(np.isfinite(monic)) and np.all(np.isfinite(num))):
        raise ValueError('gains too large: the closed loop\'s coefficients overflow a float')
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
