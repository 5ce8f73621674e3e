"""Closed-loop simulation of the PD on the passive cart: the continuous linear loop or the rig.

fidelity='linear': the continuous loop (plant state space + continuous filtered PD, no
    saturation, no quantization), propagated exactly on a 1/plant_rate grid with the matrix
    exponential (first-order hold of the reference, exact for a step and for a ramp).
fidelity='rig': flexcart_core.rig.Rig + flexcart_core.pd.DiscretePD in the lockstep
    timing of the node graph, sample for sample:
        for k in range(n):
            if k % D == 0: u = pd.update(r_k, counts_to_position(rig.encoder_counts()[-1]))
            rig.step(u)
    D = plant_rate / controller_rate; sample k is the state after k plant steps.
The ladder of fidelity (ladder.py) uses the intermediate switches of `simulate_rig`.

Positions are absolute (x = 0 at the centre of the travel); the setpoint is a displacement of
the controlled cart from where it starts (the encoders are zeroed at start-up), so the target
is initial_position + setpoint. SI units: m, s, V, A, W.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from .model import plant_matrices
from .params import RigParams
from .pd import DEFAULT_TAU, DERIVATIVE_ON, PD_FORMS, DiscretePD, SetpointShaper, controller_divisor
from .quantizers import counts_to_position, dac_code, position_from_counts
from .rig import Rig
from .spec import steady_state_error
from .stepinfo import lti_stepinfo, nan_stepinfo, sampled_stepinfo

FIDELITIES = ('linear', 'rig')


@dataclass
class SimResult:
    """Time series of one closed-loop run (sample k at t[k]; T samples, N carts).

    position, velocity: (T, N); current, voltage, power, command, reference: (T,).
    For 'rig' runs voltage[k] and power[k] are those of the plant step that led to sample k
    (as the plant node publishes them; 0 at k = 0) and command[k] is the controller output
    in force from sample k on (before D/A); counts (T, N) are the encoder counts.
    For 'linear' runs voltage = command = the continuous PD output u(t).
    """
    fidelity: str
    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    current: np.ndarray
    voltage: np.ndarray
    power: np.ndarray
    command: np.ndarray
    reference: np.ndarray
    setpoint: float
    initial_position: np.ndarray
    voltage_limit: float
    max_current: float
    travel: float
    counts: np.ndarray | None = None
    at_end_stop: np.ndarray | None = None
    unsaturated_command: np.ndarray | None = None
    dac_code: np.ndarray | None = None
    settings: dict = field(default_factory=dict)
    exact_stepinfo: dict | None = None   # linear runs without rate limit: lti_stepinfo of the loop

    # -- derived figures -----------------------------------------------------------------------

    @property
    def target(self) -> float:
        """Where the controlled cart is asked to go (m, absolute)."""
        return float(self.initial_position[-1] + self.setpoint)

    @property
    def peak_current(self) -> float:
        return float(np.max(np.abs(self.current)))

    @property
    def peak_power(self) -> float:
        return float(np.max(np.abs(self.power)))

    @property
    def peak_voltage(self) -> float:
        return float(np.max(np.abs(self.voltage)))

    @property
    def peak_command(self) -> float:
        """Largest |PD output| before saturation (V)."""
        c = self.unsaturated_command if self.unsaturated_command is not None else self.command
        return float(np.max(np.abs(c)))

    @property
    def saturated(self) -> bool:
        """True if the PD asked for more than +-voltage_limit at any sample.

        For recorded graph runs only the clamped command is known: at the limit counts."""
        if self.unsaturated_command is None and self.fidelity == 'graph':
            return not self.peak_command < self.voltage_limit
        return not self.peak_command <= self.voltage_limit     # NaN (a run that diverged): not within

    @property
    def over_current(self) -> bool:
        """True if |current| exceeded the recommended maximum (1 A on the rig), or is NaN (the
        run diverged: an unstable loop's state overflowed)."""
        return not self.peak_current <= self.max_current

    @property
    def reached_end_stop(self) -> bool:
        if self.at_end_stop is not None:
            return bool(np.any(self.at_end_stop))
        return bool(np.any(np.abs(self.position) >= 0.5 * self.travel))

    def measured_position(self) -> np.ndarray:
        """The controlled cart's position as the encoder sees it (m, absolute); truth for 'linear'."""
        if self.counts is None:
            return self.position[:, -1]
        return position_from_counts(self.counts[:, -1], self.settings['encoder_resolution'],
                                    self.initial_position[-1])

    def stepinfo(self, source: str = 'truth', settling_band: float = 0.02) -> dict:
        """MATLAB-style stepinfo of the controlled cart (sampled data, linear interpolation).

        source 'truth' (ground-truth position) or 'encoder' (counts); y_initial = the start
        position, y_final = the value the data end at (mean of the last 1 %), as MATLAB's
        stepinfo(y, t) does with recorded data.
        """
        y = self.position[:, -1] if source == 'truth' else self.measured_position()
        if not np.all(np.isfinite(y)):
            return nan_stepinfo()
        return sampled_stepinfo(self.t, y, y_initial=float(self.initial_position[-1]),
                                settling_band=settling_band)

    @property
    def final_position(self) -> float:
        tail = max(1, int(round(0.01 * self.t.size)))
        return float(np.mean(self.position[-tail:, -1]))

    @property
    def sse(self) -> float:
        """Steady-state error, signed, as a fraction of the step (spec.steady_state_error)."""
        return steady_state_error(self.target, self.final_position, float(self.initial_position[-1]))

    def summary(self) -> dict:
        """JSON-ready figures of the run."""
        return {
            'fidelity': self.fidelity,
            'settings': self.settings,
            'setpoint': self.setpoint,
            'target': self.target,
            'duration': float(self.t[-1]),
            'samples': int(self.t.size),
            'stepinfo': self.stepinfo(),
            'stepinfo_encoder': self.stepinfo('encoder') if self.counts is not None else None,
            'exact_stepinfo': self.exact_stepinfo,
            'final_position': self.final_position,
            'sse': self.sse,
            'peak_current': self.peak_current,
            'peak_power': self.peak_power,
            'peak_voltage': self.peak_voltage,
            'peak_command': self.peak_command,
            'saturated': self.saturated,
            'over_current': self.over_current,
            'reached_end_stop': self.reached_end_stop,
            'voltage_limit': self.voltage_limit,
            'max_current': self.max_current,
        }


# ---------------------------------------------------------------------------------------------
# Checks shared by both fidelities
# ---------------------------------------------------------------------------------------------

def _check(kp, kd, tau, pd_form, derivative_on, plant_rate, controller_rate, duration, setpoint):
    for name, v in (('kp', kp), ('kd', kd), ('setpoint', setpoint)):
        if not math.isfinite(v):
            raise ValueError(f'{name} must be finite, got {v}')
    if not (math.isfinite(tau) and tau > 0):
        raise ValueError(f'tau must be > 0 s, got {tau}')
    if pd_form not in PD_FORMS:
        raise ValueError(f'pd_form must be one of {", ".join(PD_FORMS)}, got {pd_form!r}')
    if derivative_on not in DERIVATIVE_ON:
        raise ValueError(f'derivative_on must be one of {", ".join(DERIVATIVE_ON)}, got {derivative_on!r}')
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f'duration must be > 0 s, got {duration}')
    if not (plant_rate > 0 and controller_rate > 0):
        raise ValueError('plant_rate and controller_rate must be > 0 Hz')
    divisor = controller_divisor(plant_rate, controller_rate)
    if divisor is None:
        raise ValueError(f'plant_rate ({plant_rate} Hz) must be a whole multiple of controller_rate '
                         f'({controller_rate} Hz)')
    return divisor


def _initial(params: RigParams, initial_position) -> np.ndarray:
    n = params.n_carts
    if np.ndim(initial_position) == 0:
        return np.full(n, float(initial_position))
    x0 = np.asarray(initial_position, dtype=float)
    if x0.shape != (n,):
        raise ValueError(f'initial_position needs 1 or {n} values')
    return x0


def _settings(params, kp, kd, tau, pd_form, derivative_on, plant_rate, controller_rate, rate_limit,
              prefilter_tau, **extra):
    d = dict(kp=kp, kd=kd, tau=tau, pd_form=pd_form, derivative_on=derivative_on, plant_rate=plant_rate,
             controller_rate=controller_rate, rate_limit=rate_limit, prefilter_tau=prefilter_tau,
             n_carts=params.n_carts, encoder_resolution=params.encoder_resolution)
    d.update(extra)
    return d


# ---------------------------------------------------------------------------------------------
# Linear fidelity
# ---------------------------------------------------------------------------------------------

def closed_loop_matrices(params: RigParams, kp: float, kd: float, tau: float = DEFAULT_TAU,
                         pd_form: str = 'filtered-derivative', derivative_on: str = 'error',
                         prefilter_tau: float | None = None):
    """Continuous closed loop X' = Acl X + Bcl r, X = [plant x (2N+1), z1, z2 (, r_f)].

    z1: filtered error (tau z1' = p - z1), z2: filtered derivative input (tau z2' = q - z2), with
    p = r_f - y and q = p ('error') or -y ('measurement'), so that
        Kd s/(tau s + 1) q = (Kd/tau)(q - z2),   1/(tau s + 1) p = z1.
    r_f = r, or the prefiltered reference (tau_pf r_f' = r - r_f) when prefilter_tau is given.
    This is a state-space realization of pd.controller_coefficients' C(s) (with derivative_on
    'measurement' a two-input law that no single C(s) describes).
    Returns (Acl, Bcl, Cu, Du): u = Cu X + Du r is the PD output.
    """
    A, B = plant_matrices(params)
    n = params.n_carts
    ns = A.shape[0]
    has_pf = prefilter_tau is not None
    size = ns + 2 + (1 if has_pf else 0)
    # Linear maps of the state/reference to p, q and u (rows over [X, r]).
    y = np.zeros(size + 1)
    y[n - 1] = 1.0
    rf = np.zeros(size + 1)
    if has_pf:
        rf[ns + 2] = 1.0
    else:
        rf[size] = 1.0
    p = rf - y
    q = p if derivative_on == 'error' else -y
    z1 = np.zeros(size + 1)
    z1[ns] = 1.0
    z2 = np.zeros(size + 1)
    z2[ns + 1] = 1.0
    if pd_form == 'filtered-derivative':
        u = kp * p + (kd / tau) * (q - z2)
    else:
        u = kp * z1 + (kd / tau) * (q - z2)
    M = np.zeros((size, size + 1))
    M[:ns] = A @ np.eye(ns, size + 1) + B @ u[None, :]
    M[ns] = (p - z1) / tau
    M[ns + 1] = (q - z2) / tau
    if has_pf:
        r_row = np.zeros(size + 1)
        r_row[size] = 1.0
        M[ns + 2] = (r_row - rf) / prefilter_tau
    return M[:, :size], M[:, size:], u[:size], float(u[size])


def _foh_matrices(Acl: np.ndarray, Bcl: np.ndarray, h: float):
    """First-order-hold discretization: X_{k+1} = Ad X_k + B0 r_k + B1 r_{k+1} (exact for linear r)."""
    n = Acl.shape[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n] = Acl * h
    M[:n, n:n + 1] = Bcl * h
    M[n, n + 1] = 1.0
    E = scipy.linalg.expm(M)
    Ad = E[:n, :n]
    G0 = E[:n, n:n + 1]
    G1 = E[:n, n + 1:n + 2]
    # r(t) = r_k + (r_{k+1} - r_k) t/h  ->  X_{k+1} = Ad X_k + (G0 - G1) r_k + G1 r_{k+1}
    return Ad, (G0 - G1)[:, 0], G1[:, 0]


def reference_signal(t: np.ndarray, setpoint: float, rate_limit: float | None) -> np.ndarray:
    """Continuous reference at the times t: a step, or a ramp at rate_limit (m/s) up to it."""
    if rate_limit is None:
        return np.full(t.shape, float(setpoint))
    return np.sign(setpoint) * np.minimum(abs(setpoint), rate_limit * t)


def simulate_linear(params: RigParams, kp: float, kd: float, setpoint: float = 0.1, duration: float = 10.0,
                    tau: float = DEFAULT_TAU, pd_form: str = 'filtered-derivative', plant_rate: float = 1000.0,
                    derivative_on: str = 'error', initial_position=0.0, rate_limit: float | None = None,
                    prefilter_tau: float | None = None) -> SimResult:
    """The continuous linear loop sampled at 1/plant_rate (exact at the samples)."""
    x0 = _initial(params, initial_position)
    n = params.n_carts
    h = 1.0 / plant_rate
    steps = int(round(duration * plant_rate))
    Acl, Bcl, Cu, Du = closed_loop_matrices(params, kp, kd, tau, pd_form, derivative_on, prefilter_tau)
    Ad, G0, G1 = _foh_matrices(Acl, Bcl, h)
    t = np.arange(steps + 1) * h
    r = reference_signal(t, setpoint, rate_limit)
    X = np.zeros((steps + 1, Acl.shape[0]))
    # Work in displacement from the start (the chain has no spring to ground: translation-invariant).
    for k in range(steps):
        X[k + 1] = Ad @ X[k] + G0 * r[k] + G1 * r[k + 1]
    # At t = 0+ the step is already applied (r(0) = setpoint): u includes the direct feedthrough.
    u = X @ Cu + Du * r
    position = X[:, :n] + x0
    velocity = X[:, n:2 * n]
    current = X[:, 2 * n]
    exact = None
    if rate_limit is None and np.all(np.isfinite(X)):
        exact = _exact_stepinfo(Acl, Bcl, n, setpoint, float(x0[-1]))
    return SimResult(
        fidelity='linear', t=t, position=position, velocity=velocity, current=current, voltage=u.copy(),
        power=u * current, command=u.copy(), reference=r, setpoint=float(setpoint), initial_position=x0,
        voltage_limit=params.voltage_limit, max_current=params.max_current, travel=params.travel,
        settings=_settings(params, kp, kd, tau, pd_form, derivative_on, plant_rate, None, rate_limit,
                           prefilter_tau), exact_stepinfo=exact)


def _exact_stepinfo(Acl, Bcl, n, setpoint, y0):
    """lti_stepinfo of the loop r -> y (unit step), scaled to the step of `setpoint` from y0."""
    import control
    C = np.zeros((1, Acl.shape[0]))
    C[0, n - 1] = 1.0
    if np.max(np.real(np.linalg.eigvals(Acl))) >= 0:
        return nan_stepinfo()
    tf = control.ss2tf(control.ss(Acl, Bcl[:, None] if Bcl.ndim == 1 else Bcl, C, 0.0))
    num = np.asarray(tf.num[0][0], float)
    den = np.asarray(tf.den[0][0], float)
    info = lti_stepinfo(num, den)
    scale = setpoint
    out = dict(info)
    for key in ('SettlingMin', 'SettlingMax', 'Peak'):
        out[key] = info[key] * abs(scale)
    if scale < 0:
        out['SettlingMin'], out['SettlingMax'] = -info['SettlingMax'] * abs(scale), -info['SettlingMin'] * abs(scale)
    out['SettlingMin'] += y0
    out['SettlingMax'] += y0
    return out


# ---------------------------------------------------------------------------------------------
# Rig fidelity (lockstep, sample for sample what the node graph does)
# ---------------------------------------------------------------------------------------------

class _RigTrace:
    """The time series of a lockstep rig run, filled sample by sample (T samples, n carts)."""

    def __init__(self, T: int, n: int):
        self.position = np.empty((T, n))
        self.velocity = np.empty((T, n))
        self.current = np.empty(T)
        self.voltage = np.empty(T)
        self.power = np.empty(T)
        self.command = np.empty(T)
        self.unsat = np.empty(T)
        self.reference = np.empty(T)
        self.counts = np.empty((T, n), dtype=np.int64)
        self.stops = np.empty((T, n), dtype=bool)
        self.codes = np.empty(T, dtype=np.int64)
        self._n = n
        self._no_stop = np.zeros(n, dtype=bool)

    def record(self, k: int, rig: Rig, code: int) -> None:
        """The rig's state at sample k; code: the D/A code of the step that led to it."""
        n = self._n
        x = rig.state_vector()
        self.position[k] = x[:n]
        self.velocity[k] = x[n:2 * n]
        self.current[k] = x[2 * n]
        v = rig.applied_voltage
        self.voltage[k] = v
        self.power[k] = v * x[2 * n]
        held = rig.held_carts
        if held:
            self.stops[k] = [i in held for i in range(n)]
        else:
            self.stops[k] = self._no_stop
        self.counts[k] = rig.counts
        self.codes[k] = code


def simulate_rig(params: RigParams, kp: float, kd: float, setpoint: float = 0.1, duration: float = 10.0,
                 tau: float = DEFAULT_TAU, pd_form: str = 'filtered-derivative', plant_rate: float = 1000.0,
                 controller_rate: float = 500.0, derivative_on: str = 'error', initial_position=0.0,
                 rate_limit: float | None = None, prefilter_tau: float | None = None,
                 encoder_noise: float = 0.0, rng_seed=None, *, dac_quantization: bool = True,
                 saturation: bool = True, end_stops: bool = True,
                 encoder_quantization: bool = True) -> SimResult:
    """Rig + DiscretePD in lockstep. The switches remove parts of the hardware (ladder rungs)."""
    D = _check(kp, kd, tau, pd_form, derivative_on, plant_rate, controller_rate, duration, setpoint)
    x0 = _initial(params, initial_position)
    n = params.n_carts
    dt = 1.0 / plant_rate
    steps = int(round(duration * plant_rate))
    rig = Rig(params, dt=dt, initial_position=x0, encoder_noise=encoder_noise, rng_seed=rng_seed,
              dac_quantization=dac_quantization, saturation=saturation, end_stops=end_stops)
    limit = params.voltage_limit if saturation else math.inf
    pd = DiscretePD(kp, kd, tau=tau, dt=D * dt, form=pd_form, voltage_limit=limit, derivative_on=derivative_on)
    shaper = SetpointShaper(rate_limit=rate_limit, prefilter_tau=prefilter_tau, dt=D * dt)
    trace = _RigTrace(steps + 1, n)
    trace.record(0, rig, 0)
    last = n - 1
    u = u_raw = r_k = 0.0
    for k in range(steps + 1):
        if k % D == 0:
            r_k = shaper.update(setpoint) if shaper.active else float(setpoint)
            if encoder_quantization:
                y = counts_to_position(trace.counts[k, last], params)
            else:
                y = float(trace.position[k, last] - x0[last])
            u = pd.update(r_k, y)
            u_raw = pd.last_unsaturated
        trace.command[k] = u
        trace.unsat[k] = u_raw
        trace.reference[k] = r_k
        if k == steps:
            break
        rig.step(u)
        trace.record(k + 1, rig, dac_code(u, params))
    return SimResult(
        fidelity='rig', t=np.arange(steps + 1) * dt, position=trace.position, velocity=trace.velocity,
        current=trace.current, voltage=trace.voltage, power=trace.power, command=trace.command,
        reference=trace.reference, setpoint=float(setpoint), initial_position=x0,
        voltage_limit=params.voltage_limit, max_current=params.max_current, travel=params.travel,
        counts=trace.counts, at_end_stop=trace.stops, unsaturated_command=trace.unsat, dac_code=trace.codes,
        settings=_settings(params, kp, kd, tau, pd_form, derivative_on, plant_rate, controller_rate, rate_limit,
                           prefilter_tau, encoder_noise=encoder_noise, dac_quantization=dac_quantization,
                           saturation=saturation, end_stops=end_stops,
                           encoder_quantization=encoder_quantization))


def simulate(params: RigParams, kp: float, kd: float, setpoint: float = 0.1, duration: float = 10.0,
             fidelity: str = 'linear', tau: float = DEFAULT_TAU, pd_form: str = 'filtered-derivative',
             plant_rate: float = 1000.0, controller_rate: float = 500.0, derivative_on: str = 'error',
             initial_position=0.0, rate_limit: float | None = None, prefilter_tau: float | None = None,
             encoder_noise: float = 0.0, rng_seed=None) -> SimResult:
    """Closed-loop step of `setpoint` metres on the last cart for `duration` seconds.

    fidelity 'linear' (continuous loop, exact) or 'rig' (Rig + DiscretePD, lockstep).
    rate_limit (m/s) / prefilter_tau (s) shape the reference (the remedy for the derivative
    kick and saturation, with derivative_on='measurement').
    """
    if fidelity not in FIDELITIES:
        raise ValueError(f'fidelity must be one of {", ".join(FIDELITIES)}, got {fidelity!r}')
    _check(kp, kd, tau, pd_form, derivative_on, plant_rate, controller_rate, duration, setpoint)
    if rate_limit is not None and not (math.isfinite(rate_limit) and rate_limit > 0):
        raise ValueError(f'rate_limit must be > 0 m/s, got {rate_limit}')
    if prefilter_tau is not None and not (math.isfinite(prefilter_tau) and prefilter_tau > 0):
        raise ValueError(f'prefilter_tau must be > 0 s, got {prefilter_tau}')
    if fidelity == 'linear':
        return simulate_linear(params, kp, kd, setpoint, duration, tau, pd_form, plant_rate, derivative_on,
                               initial_position, rate_limit, prefilter_tau)
    return simulate_rig(params, kp, kd, setpoint, duration, tau, pd_form, plant_rate, controller_rate,
                        derivative_on, initial_position, rate_limit, prefilter_tau, encoder_noise, rng_seed)

