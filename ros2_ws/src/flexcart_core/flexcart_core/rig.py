"""The discrete rig: what the Quanser IP02 + LFJ does between two encoder samples.

One implementation, used by `flexcart simulate --fidelity rig` and by the plant node.

Signal chain of one plant step (period dt, SI units):
    commanded volts (at the motor) -> / amplifier gain -> 12-bit D/A over +-dac_range -> amplifier
    gain -> clamp +-voltage_limit
    -> held constant over dt (zero-order hold) -> exact solution of x' = A x + B va
    -> end stops at +-travel/2 -> encoder counts of the new sample.

Discretization: the armature pole is about -Ra/La = -14,400 rad/s, so explicit Euler at 1 kHz
is unstable; with the input held over the step the solution is exact:
    x(t0 + h) = Ad(h) x(t0) + Bd(h) va,   [[Ad, Bd], [0, 1]] = expm([[A, B], [0, 0]] h)
(Ad, Bd) for the full step are computed once per (params, dt, set of held carts) and cached.

End stops (inelastic, constrained dynamics): a cart that reaches +-travel/2 stops dead
(velocity 0) and is held there while the net force on it pushes it into the stop. While held
its degree of freedom is removed: its position is a constant, its velocity 0 (the rows of its
position and velocity are zeroed in A, which keeps the rest of the chain exact). When cart 0 is
held the motor shaft is stopped: no back-EMF, but the armature current still follows
La i' = va - Ra i. A stop crossing or a release (the held cart's unconstrained acceleration
turning away from the stop) inside a step is located by root finding (Brent's method) on the exact
solution, the step is split there and the remainder integrated with the new set of held carts.
Limitation: only the sign at the end of each (sub)step is checked, so a cart that crosses a
stop and comes back within one step (1 ms) would be missed; at the rig's speeds (< 1 m/s, a
1 mm excursion per step at most) this does not happen for any state the dynamics can reach.

D/A and encoders: quantizers.py (one definition of each, also used here on the per-step path).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .matrix_exponential import expm
from .model import plant_matrices
from .params import RigParams
from .quantizers import clip_code, dac_lsb, dac_unclipped_code, encoder_count, volts_from_code
from .root_finding import brent_root

# Tolerance of the root finder (root_finding.brent_root) on the event time inside a step (s).
_EVENT_TIME_TOL = 1e-13
# At most this many events (stop hits / releases) are resolved within one plant step; more
# than that means chattering at a stop, and the rest of the step is integrated as is.
_MAX_EVENTS_PER_STEP = 8


# ---------------------------------------------------------------------------------------------
# Exact discretization (cached)
# ---------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=64)
def _constrained_matrices(params: RigParams, held: frozenset) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) with the carts in `held` pinned: their position and velocity rows zeroed."""
    A, B = plant_matrices(params)
    n = params.n_carts
    A = A.copy()
    B = B.copy()
    for k in held:
        A[k, :] = 0.0
        A[n + k, :] = 0.0
        B[n + k, :] = 0.0
        # Their velocity is 0: zero its column too, so nothing (back-EMF of a stopped shaft,
        # damping against a pinned cart) is fed by a velocity that is not there.
        A[:, n + k] = 0.0
    A.setflags(write=False)
    B.setflags(write=False)
    return A, B


def zoh_discretize(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold (Ad, Bd) over h seconds via expm of [[A, B], [0, 0]] h.

    The exponential is flexcart_core.matrix_exponential's, not scipy.linalg's: scipy.linalg's
    import (~0.2 s) was on the plant node's path to its first sample."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * h)
    return E[:n, :n].copy(), E[:n, n:].copy()


@functools.lru_cache(maxsize=256)
def _step_matrices(params: RigParams, dt: float, held: frozenset) -> tuple[np.ndarray, np.ndarray]:
    """Cached ZOH matrices of one full plant step for a set of held carts (Bd as a vector)."""
    A, B = _constrained_matrices(params, held)
    Ad, Bd = zoh_discretize(A, B, dt)
    Ad.setflags(write=False)
    Bd = Bd[:, 0].copy()
    Bd.setflags(write=False)
    return Ad, Bd


# ---------------------------------------------------------------------------------------------
# The rig
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RigState:
    """The rig at one sample (ground truth). SI units.

    sample: plant steps taken; time: sample * dt (s); position, velocity: per cart (m, m/s);
    current: armature current (A); voltage: motor terminal voltage applied during the step that
    led here (V, after D/A, gain and clamp); power = voltage * current (W); commanded_voltage:
    the command of that step before the D/A (V); at_end_stop: per cart, held at a stop;
    dac_code: the D/A code of that command.
    """
    sample: int
    time: float
    position: np.ndarray
    velocity: np.ndarray
    current: float
    voltage: float
    power: float
    commanded_voltage: float
    at_end_stop: np.ndarray
    dac_code: int = 0


class RigStateValues(NamedTuple):
    """RigState's per-sample fields as plain Python values (lists of floats and bools): what a
    node packs into a message every sample, without numpy arrays to build and convert back."""
    position: list
    velocity: list
    current: float
    voltage: float
    power: float
    commanded_voltage: float
    at_end_stop: list


class Rig:
    """The discrete rig: exact ZOH steps of the linear chain with D/A, saturation, end stops, encoders.

    params: RigParams; dt: plant period (s); initial_position: start position of every cart (m,
    a float for all or one per cart), within +-travel/2; encoder_noise: Gaussian std (counts);
    rng_seed: seed of the noise generator.
    The keyword-only switches take parts of the hardware out, for the ladder of fidelity
    (`flexcart ladder`): dac_quantization=False applies the commanded volts unquantized,
    saturation=False drops the +-voltage_limit clamp (and the D/A range), end_stops=False lets
    the carts run through the stops. The rig and the plant node use all.
    """

    def __init__(self, params: RigParams, dt: float = 0.001, initial_position=0.0,
                 encoder_noise: float = 0.0, rng_seed=None, *, dac_quantization: bool = True,
                 saturation: bool = True, end_stops: bool = True):
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f'dt must be a positive finite number of seconds, got {dt!r}')
        if not (math.isfinite(encoder_noise) and encoder_noise >= 0):
            raise ValueError(f'encoder_noise must be >= 0 counts, got {encoder_noise!r}')
        self.params = params
        self.dt = float(dt)
        self.n_carts = n = params.n_carts
        self.stop = 0.5 * params.travel
        start = np.broadcast_to(np.asarray(initial_position, dtype=float), (n,)).copy() \
            if np.ndim(initial_position) == 0 else np.asarray(initial_position, dtype=float)
        if start.shape != (n,):
            raise ValueError(f'initial_position needs 1 or {n} values, got {np.size(initial_position)}')
        if not np.all(np.isfinite(start)) or np.any(np.abs(start) > self.stop):
            raise ValueError(f'initial_position must lie within +-travel/2 = +-{self.stop} m, got {start.tolist()}')
        self.initial_position = start
        self._start_list = start.tolist()    # the encoders' zero, in floats (read every step)
        self.encoder_noise = float(encoder_noise)
        self.dac_quantization = bool(dac_quantization)
        self.saturation = bool(saturation)
        self.end_stops = bool(end_stops)
        self._rng = np.random.default_rng(rng_seed)
        self._lsb = dac_lsb(params)
        self._half_code = 1 << (params.dac_bits - 1)
        self._A, self._B = plant_matrices(params)
        self._A.setflags(write=False)
        self._free_step = _step_matrices(params, self.dt, frozenset())   # no cart held: every step
        self._x = np.zeros(2 * n + 1)
        self._x[:n] = start
        # A cart that starts against a stop rests there (held); the release test frees it.
        self._held = frozenset(k for k in range(n) if abs(start[k]) >= self.stop) if end_stops else frozenset()
        self.sample = 0
        self._voltage = 0.0
        self._commanded = 0.0
        self._code = 0
        self._counts = self._read_encoders()

    # -- public API --------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Simulated time of the current sample (s)."""
        return self.sample * self.dt

    def step(self, commanded_voltage: float) -> None:
        """Apply a commanded voltage over one plant period and advance one sample."""
        v = float(commanded_voltage)
        if not math.isfinite(v):
            raise ValueError(f'commanded voltage must be finite, got {commanded_voltage!r}')
        p = self.params
        lsb = self._lsb
        code = dac_unclipped_code(v / p.amplifier_gain, lsb)
        self._code = clip_code(code, self._half_code)
        if self.dac_quantization:
            u = volts_from_code(self._code if self.saturation else code, lsb) * p.amplifier_gain
        else:
            u = v
        if self.saturation:
            u = min(max(u, -p.voltage_limit), p.voltage_limit)
        self._commanded = v
        self._voltage = u
        self._advance(u)
        self.sample += 1
        self._counts = self._read_encoders()

    def encoder_counts(self) -> np.ndarray:
        """Encoder counts of every cart at the current sample (int64 array, a copy)."""
        return np.array(self._counts, dtype=np.int64)

    @property
    def counts(self) -> tuple:
        """Encoder counts of every cart at the current sample (a tuple of ints)."""
        return self._counts

    def state(self) -> RigState:
        v = self.state_values()
        return RigState(sample=self.sample, time=self.time, position=np.array(v.position),
                        velocity=np.array(v.velocity), current=v.current, voltage=v.voltage, power=v.power,
                        commanded_voltage=v.commanded_voltage, at_end_stop=np.array(v.at_end_stop),
                        dac_code=self._code)

    def state_values(self) -> RigStateValues:
        """The fields of state() as plain Python values (the plant node's path: every sample)."""
        x = self._x.tolist()
        n = self.n_carts
        current = x[2 * n]
        held = self._held
        return RigStateValues(x[:n], x[n:2 * n], current, self._voltage, self._voltage * current,
                              self._commanded, [k in held for k in range(n)])

    @property
    def held_carts(self) -> frozenset:
        """Indices of the carts held at an end stop."""
        return self._held

    # -- internals -----------------------------------------------------------------------------

    def _read_encoders(self) -> tuple:
        # encoder_count per cart in plain floats and ints (this runs every plant step).
        n = self.n_carts
        res, bits = self.params.encoder_resolution, self.params.encoder_bits
        noise = self._rng.normal(0.0, self.encoder_noise, n).tolist() if self.encoder_noise > 0 else (0.0,) * n
        x, x0 = self._x[:n].tolist(), self._start_list     # floats at once, not one by one
        return tuple([encoder_count(x[k] - x0[k], res, bits, noise[k]) for k in range(n)])

    def state_vector(self) -> np.ndarray:
        """A copy of the state x = [positions (m), velocities (m/s), current (A)] of this sample."""
        return self._x.copy()

    @property
    def applied_voltage(self) -> float:
        """Motor voltage applied during the last step (V)."""
        return self._voltage

    def _acceleration(self, x: np.ndarray, u: float, k: int) -> float:
        """Unconstrained acceleration of cart k (m/s^2) in state x: the sign says where it is pushed."""
        n = self.n_carts
        return float(self._A[n + k] @ x + self._B[n + k, 0] * u)

    def _pull(self, x: np.ndarray, u: float, k: int, side: float) -> float:
        """How hard cart k is pulled away from its stop on `side` (m/s^2; > 0 releases it).

        Forces that cancel (a chain at rest against a stop) leave round-off of either sign; a
        pull below 1e-9 of the size of the terms is treated as none, so resting carts stay put.
        """
        n = self.n_carts
        scale = float(np.abs(self._A[n + k]) @ np.abs(x) + abs(self._B[n + k, 0] * u))
        return -side * self._acceleration(x, u, k) - 1e-9 * scale

    def _release_pulled(self, x: np.ndarray, u: float) -> None:
        """Free the held carts whose net force now pulls them away from their stop."""
        for k in sorted(self._held):
            if self._pull(x, u, k, math.copysign(1.0, x[k])) > 0.0:
                self._held = self._held - {k}

    def _solution(self, x0: np.ndarray, u: float, held: frozenset, h: float) -> np.ndarray:
        if h == self.dt:
            Ad, Bd = _step_matrices(self.params, self.dt, held)
            return Ad @ x0 + Bd * u
        A, B = _constrained_matrices(self.params, held)
        Ad, Bd = zoh_discretize(A, B, h)
        return Ad @ x0 + Bd[:, 0] * u

    def _events(self, x_end: np.ndarray, u: float, held: frozenset) -> list[tuple[str, int]]:
        """Events visible at the end of a (sub)step: ('hit', k) crossings, ('release', k) pulls."""
        n = self.n_carts
        events = []
        for k in range(n):
            if k in held:
                if self._pull(x_end, u, k, math.copysign(1.0, x_end[k])) > 0.0:
                    events.append(('release', k))
            elif abs(x_end[k]) > self.stop:
                events.append(('hit', k))
        return events

    def _event_function(self, kind: str, k: int, x0, u, held, side):
        def g(h):
            x = self._solution(x0, u, held, h) if h > 0 else x0
            if kind == 'hit':
                return abs(x[k]) - self.stop
            return self._pull(x, u, k, side)
        return g

    def _advance(self, u: float) -> None:
        x = self._x
        if not self.end_stops:
            self._x = self._solution(x, u, frozenset(), self.dt)
            return
        self._release_pulled(x, u)
        remaining = self.dt
        if not self._held:
            # Fast path (no cart at a stop): one cached exact step unless a stop is crossed (the
            # test in plain floats: numpy's reductions cost ~3 us on two numbers).
            Ad, Bd = self._free_step
            x_end = Ad @ x + Bd * u
            if max(map(abs, x_end[:self.n_carts].tolist())) <= self.stop:
                self._x = x_end
                return
        for _ in range(_MAX_EVENTS_PER_STEP):
            held = self._held
            x_end = self._solution(x, u, held, remaining)
            events = self._events(x_end, u, held)
            if not events:
                self._x = x_end
                return
            # Earliest event: root of its event function on [0, remaining].
            first_time, first = remaining, None
            for kind, k in events:
                side = math.copysign(1.0, x_end[k]) if kind == 'hit' else math.copysign(1.0, x[k])
                g = self._event_function(kind, k, x, u, held, side)
                g0 = g(0.0)
                if g0 >= 0.0:
                    t_event = 0.0
                else:
                    t_event = brent_root(g, 0.0, remaining, _EVENT_TIME_TOL)
                if t_event < first_time or first is None:
                    first_time, first = t_event, (kind, k, side)
            kind, k, side = first
            x = self._solution(x, u, held, first_time) if first_time > 0 else x.copy()
            n = self.n_carts
            if kind == 'hit':
                # Inelastic impact: the cart stops dead at the stop; a stopped cart 0 stops the shaft.
                x[k] = side * self.stop
                x[n + k] = 0.0
                self._held = held | {k}
                # If the force already pulls it back, it leaves the stop at once (with v = 0).
                self._release_pulled(x, u)
            else:
                self._held = held - {k}
            remaining -= first_time
            if remaining <= _EVENT_TIME_TOL:
                self._x = x
                return
        # Chattering: integrate what is left with the current set, then clamp honestly.
        x = self._solution(x, u, self._held, remaining)
        n = self.n_carts
        for k in range(n):
            if abs(x[k]) > self.stop:
                x[k] = math.copysign(self.stop, x[k])
                x[n + k] = 0.0
                self._held = self._held | {k}
        self._x = x
