"""The PD law of the flexcart controller (plain Python, no ROS): continuous C(s) and its discretization.

Continuous laws (unity feedback, e = r - y, y the controlled cart's position in m, u in V):
    'filtered-derivative' (default):  C(s) = Kp + Kd s / (tau s + 1)
    'filtered-pd':                    C(s) = (Kp + Kd s) / (tau s + 1)
With derivative_on='measurement' the derivative term acts on -y instead of e (same loop
dynamics, but a setpoint step causes no derivative kick).

Discretization: ramp-invariant (first-order hold), i.e. the exact response of the continuous
law to an error signal interpolated linearly between the controller samples. Why: with
dt = 2 ms and tau = 5 ms the filter pole s = -1/tau = -200 is close to the sample rate, so
approximations differ visibly (Tustin puts it at z = (1 - dt/2tau)/(1 + dt/2tau) = 0.6667,
backward Euler at 1/(1 + dt/tau) = 0.7143); the ramp-invariant map keeps the pole exactly at
z = exp(-dt/tau) = exp(-0.4) = 0.670320, the derivative gain Kd exactly at low frequency, and
the filtered derivative of a ramp exact, which is what a slowly moving cart looks like.
Per sample, with a = exp(-dt/tau) and slopes m_p = (p_k - p_{k-1})/dt, m_q = (q_k - q_{k-1})/dt
of the proportional input p (= e) and derivative input q (= e, or -y on 'measurement'), the
filtered derivative g (tau g' + g = q') and the filtered error h (tau h' + h = p) advance as
    g_k = a g_{k-1} + (1 - a) m_q
    h_k = a h_{k-1} + (1 - a) p_{k-1} + m_p (dt - tau (1 - a))
and u_k = Kp p_k + Kd g_k ('filtered-derivative') or u_k = Kp h_k + Kd g_k ('filtered-pd').
The states are gain-independent, so set_gains keeps them consistent.
After reset() the law starts from rest: previous inputs 0 and g = h = 0 (a setpoint step at t = 0
is seen as a step of e from 0, as in the continuous loop). Ramp invariance spreads a step over
the sample before it, so the first derivative kick is Kd (1 - a)/dt = 164.8 Kd per metre of step
instead of the continuous Kd/tau = 200 Kd at t = 0+ (which lasts far less than a sample).

Saturation: the output is clamped at +-voltage_limit; `last_unsaturated` keeps the law's value.
There is no integrator, and the filter state depends only on the inputs, so saturation
cannot wind anything up.
"""
from __future__ import annotations

import math

PD_FORMS = ('filtered-derivative', 'filtered-pd')
DERIVATIVE_ON = ('error', 'measurement')
DEFAULT_TAU = 0.005          # s, the seed's 1/200 s derivative filter
# The gains the PD node takes (its declared parameter ranges); the commands that run the discrete
# PD (ladder, report) hold to them too: beyond them the unsaturated rungs overflow a float.
KP_RANGE = (-1000.0, 1000.0)     # V/m
KD_RANGE = (-100.0, 100.0)       # V*s/m


def controller_coefficients(kp: float, kd: float, tau: float = DEFAULT_TAU,
                            form: str = 'filtered-derivative') -> tuple:
    """(num, den) of the continuous C(s), highest power first:
    'filtered-derivative' ((Kp tau + Kd) s + Kp)/(tau s + 1), 'filtered-pd' (Kd s + Kp)/(tau s + 1).

    kp, kd: scalars, or arrays (M,) for a batch of gain pairs (then num is (2, M))."""
    if form not in PD_FORMS:
        raise ValueError(f'unknown PD form {form!r} (choose from {", ".join(PD_FORMS)})')
    if not (math.isfinite(tau) and tau >= 0.0):
        raise ValueError(f'tau must be a finite number >= 0, got {tau}')
    import numpy as np    # here, not at the top: the controller node imports this module and needs no numpy
    s_coefficient = kp * tau + kd if form == 'filtered-derivative' else kd
    num = np.array([s_coefficient, kp], dtype=float)
    den = np.array([tau, 1.0], dtype=float)
    return num, den


def controller_divisor(plant_rate: float, controller_rate: float) -> int | None:
    """D = plant_rate / controller_rate if it is a whole number >= 1 (the controller answers every
    D-th plant sample in lockstep), else None."""
    ratio = plant_rate / controller_rate
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        return None
    return int(round(ratio))


def _finite(name: str, value, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f'{name} must be a number, got {value!r}')
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f'{name} must be finite, got {value!r}')
    if positive and not value > 0:
        raise ValueError(f'{name} must be > 0, got {value!r}')
    return value


def filter_pole(tau: float, dt: float) -> float:
    """The discrete pole of the derivative filter: exp(-dt/tau)."""
    return math.exp(-dt / tau)


class DiscretePD:
    """Filtered PD, ramp-invariant discretization, output saturated at +-voltage_limit (V).

    kp (V/m), kd (V*s/m), tau (s), dt (s, the controller period), form in PD_FORMS,
    derivative_on in DERIVATIVE_ON.
    """

    def __init__(self, kp: float, kd: float, tau: float = DEFAULT_TAU, dt: float = 0.002,
                 form: str = 'filtered-derivative', voltage_limit: float = 5.0,
                 derivative_on: str = 'error'):
        if form not in PD_FORMS:
            raise ValueError(f'form must be one of {", ".join(PD_FORMS)}, got {form!r}')
        if derivative_on not in DERIVATIVE_ON:
            raise ValueError(f'derivative_on must be one of {", ".join(DERIVATIVE_ON)}, got {derivative_on!r}')
        self.kp = _finite('kp', kp)
        self.kd = _finite('kd', kd)
        self.tau = _finite('tau', tau, positive=True)
        self.dt = _finite('dt', dt, positive=True)
        # math.inf is allowed: no saturation (the ladder's unsaturated rungs).
        self.voltage_limit = (math.inf if voltage_limit == math.inf
                              else _finite('voltage_limit', voltage_limit, positive=True))
        self.form = form
        self.derivative_on = derivative_on
        self._discretize()
        self.reset()

    # -- coefficients ------------------------------------------------------------------------

    def _discretize(self) -> None:
        a = filter_pole(self.tau, self.dt)
        self._a = a
        self._one_minus_a = 1.0 - a
        # Response of tau h' + h = t over one period, at its end: dt - tau (1 - a).
        self._ramp_gain = self.dt - self.tau * (1.0 - a)

    @property
    def pole(self) -> float:
        """Discrete filter pole exp(-dt/tau)."""
        return self._a

    def reset(self) -> None:
        """Back to rest: filter states 0, previous inputs 0, no pending bump."""
        self._g = 0.0       # filtered derivative of q: tau g' + g = q'      (m/s)
        self._h = 0.0       # filtered p: tau h' + h = p ('filtered-pd' only) (m)
        self._p_prev = 0.0
        self._q_prev = 0.0
        self._bump = 0.0
        self.last_unsaturated = 0.0
        self.last_output = 0.0

    def restart(self, setpoint: float, measurement: float) -> None:
        """Restart at rest at the present inputs (after a gap in the samples): as if setpoint and
        measurement had held these values for ever. The next update() with the same inputs gives
        Kp * e: no derivative kick from the jump across the gap, no bump."""
        r, y = float(setpoint), float(measurement)
        if not (math.isfinite(r) and math.isfinite(y)):
            raise ValueError(f'setpoint and measurement must be finite, got {setpoint!r}, {measurement!r}')
        p = r - y
        self._g = 0.0
        self._h = p
        self._p_prev = p
        self._q_prev = p if self.derivative_on == 'error' else -y
        self._bump = 0.0

    # -- the law -----------------------------------------------------------------------------

    def _output(self, p: float, g: float, h: float) -> float:
        if self.form == 'filtered-pd':
            return self.kp * h + self.kd * g
        return self.kp * p + self.kd * g

    def update(self, setpoint: float, measurement: float) -> float:
        """One controller sample: setpoint and measured position (m) -> saturated voltage (V)."""
        r = float(setpoint)
        y = float(measurement)
        if not (math.isfinite(r) and math.isfinite(y)):
            raise ValueError(f'setpoint and measurement must be finite, got {setpoint!r}, {measurement!r}')
        p = r - y
        q = p if self.derivative_on == 'error' else -y
        m_p = (p - self._p_prev) / self.dt
        m_q = (q - self._q_prev) / self.dt
        self._g = self._a * self._g + self._one_minus_a * m_q
        self._h = self._a * self._h + self._one_minus_a * self._p_prev + m_p * self._ramp_gain
        self._p_prev = p
        self._q_prev = q
        u = self._output(p, self._g, self._h) + self._bump
        self._bump *= self._a
        self.last_unsaturated = u
        out = min(max(u, -self.voltage_limit), self.voltage_limit)
        self.last_output = out
        return out

    def set_gains(self, kp: float | None = None, kd: float | None = None, tau: float | None = None,
                  bumpless: bool = True) -> None:
        """Change gains while running (None keeps a value).

        The filter states are gain-independent signals (the filtered derivative and the filtered
        error), so they stay consistent across the change. With bumpless=True the jump the new
        law would make at the last inputs is carried as an offset decaying with the filter pole
        (time constant tau), so the voltage stays continuous; bumpless=False switches at once.
        """
        new_kp = self.kp if kp is None else _finite('kp', kp)
        new_kd = self.kd if kd is None else _finite('kd', kd)
        new_tau = self.tau if tau is None else _finite('tau', tau, positive=True)
        old_output = self._output(self._p_prev, self._g, self._h) + self._bump
        self.kp, self.kd, self.tau = new_kp, new_kd, new_tau
        self._discretize()
        new_output = self._output(self._p_prev, self._g, self._h)
        self._bump = (old_output - new_output) if bumpless else 0.0


class SetpointShaper:
    """Reference shaping for a setpoint step (the remedy of derivative kick and saturation).

    rate_limit: largest reference slew (m/s), None for none; prefilter_tau: time constant of a
    first-order prefilter 1/(tau s + 1) (s), None for none; dt: update period (s); initial: the
    reference at rest before the first update (m). The rate limit is applied first, then the
    prefilter (exact ZOH discretization, pole exp(-dt/tau)).
    """

    def __init__(self, rate_limit: float | None = None, prefilter_tau: float | None = None,
                 dt: float = 0.002, initial: float = 0.0):
        self.rate_limit = None if rate_limit is None else _finite('rate_limit', rate_limit, positive=True)
        self.prefilter_tau = None if prefilter_tau is None else _finite('prefilter_tau', prefilter_tau, positive=True)
        self.dt = _finite('dt', dt, positive=True)
        self._pole = math.exp(-self.dt / self.prefilter_tau) if self.prefilter_tau else 0.0
        self.reset(initial)

    @property
    def active(self) -> bool:
        return self.rate_limit is not None or self.prefilter_tau is not None

    def reset(self, value: float = 0.0) -> None:
        self._limited = float(value)
        self._filtered = float(value)

    def update(self, setpoint: float) -> float:
        """The shaped reference for this sample (m)."""
        r = _finite('setpoint', setpoint)
        if self.rate_limit is not None:
            step = self.rate_limit * self.dt
            self._limited += min(max(r - self._limited, -step), step)
        else:
            self._limited = r
        if self.prefilter_tau is not None:
            self._filtered = self._pole * self._filtered + (1.0 - self._pole) * self._limited
        else:
            self._filtered = self._limited
        return self._filtered
