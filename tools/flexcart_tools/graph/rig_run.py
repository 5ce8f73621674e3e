"""What a `flexcart_rig` run gives back, and the checks on it: the ROS-free half of the pytest rig.

`RigRun` holds the arrays of one lockstep run of a user's controller against the plant
(pytest_rig.py / rig_harness.py record them over the wire): sample k of the plant at t[k] = k /
rate, ground truth from PlantState, counts from EncoderCounts, one command per controller tick
from MotorCommand. `assemble_run` turns the recorded messages (already plain tuples) into a
RigRun and says, in one line, what is missing. Nothing here imports rclpy.

Step-response figures follow the rest of the project: MATLAB stepinfo field names
(stepinfo.sampled_stepinfo), the passive (last) cart, displacement from where it started, and the
spec of spec.spec_checks (SettlingTime < 5 s, Overshoot < 10 %, |sse| < 5 % of the step),
judged as `flexcart analyze` judges a bag: stepinfo with the response's own final value (mean of
the last 1 % of the samples), sse = (setpoint - final) / setpoint.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flexcart_core.spec import spec_checks, steady_state_error
from flexcart_core.errors import FlexcartError
from flexcart_core.stepinfo import nan_stepinfo, sampled_stepinfo

SOURCES = ('truth', 'encoder')


class RigError(FlexcartError):
    """A rig run that could not complete (silent controller, no controller, cross-talk, bad
    parameter). The message is one line that says what and which sample."""


@dataclass
class RigRun:
    """One lockstep run: T = n_steps + 1 plant samples, N carts, M controller ticks.

    t (T,) s; positions, velocities (T, N) m, m/s ground truth (PlantState); counts (T, N)
    encoder counts (EncoderCounts, int64); voltage (T,) V at the motor after D/A and amplifier
    (the plant step that led to sample k, 0 at k = 0); current (T,) A; commanded (T,) V the
    command applied over that step as the plant took it (0 at k = 0); encoder_received (T,) False
    for a sample the plant dropped on purpose (drop_probability: counts holds the previous
    sample's counts, as the controller does); commands (M,) V the MotorCommand
    answering each controller tick, in tick order; tick_samples (M,) the plant sample each
    answers (0, D, 2D, ... up to the last sample that drove a step).
    """
    t: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    counts: np.ndarray
    voltage: np.ndarray
    current: np.ndarray
    commanded: np.ndarray
    commands: np.ndarray
    tick_samples: np.ndarray
    encoder_resolution: float
    rate: float
    controller_rate: float
    timed_out: np.ndarray | None = None
    encoder_received: np.ndarray | None = None   # (T,) False where the plant dropped the sample
    wall_time: float = math.nan          # s from the plant's first sample to its last
    settings: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def displacement(self, source: str = 'truth') -> np.ndarray:
        """The passive cart's displacement from its start (m): ground truth or encoder counts."""
        if source not in SOURCES:
            raise ValueError(f'source must be one of {", ".join(SOURCES)}, got {source!r}')
        if source == 'truth':
            return self.positions[:, -1] - self.positions[0, -1]
        return self.counts[:, -1] * self.encoder_resolution

    def final_value(self, source: str = 'truth') -> float:
        y = self.displacement(source)
        tail = max(1, int(round(0.01 * y.size)))
        return float(np.mean(y[-tail:]))

    def stepinfo(self, setpoint: float | None = None, source: str = 'truth',
                 settling_band: float = 0.02) -> dict:
        """MATLAB stepinfo of the passive cart's displacement (RiseTime, SettlingTime,
        SettlingMin, SettlingMax, Overshoot, Undershoot, Peak, PeakTime).

        setpoint None: `stepinfo(y, t)`, the response judged against its own final value (as
        `flexcart analyze` and `flexcart simulate` do); a number: `stepinfo(y, t, yfinal)`, the
        response judged against the setpoint (m, a displacement of the passive cart)."""
        y = self.displacement(source)
        if not np.all(np.isfinite(y)):
            return nan_stepinfo()
        if setpoint is not None:
            setpoint = _check_setpoint(setpoint)     # 'abc' or [0.01]: the same message as sse's
        return sampled_stepinfo(self.t, y, y_final=setpoint, y_initial=0.0, settling_band=settling_band)

    def sse(self, setpoint: float, source: str = 'truth') -> float:
        """Steady-state error as a fraction of the step: (setpoint - final value) / setpoint."""
        setpoint = _check_setpoint(setpoint)
        return steady_state_error(setpoint, self.final_value(source))

    def spec_checks(self, setpoint: float, source: str = 'truth') -> dict:
        """{'settling': Ts < 5 s, 'overshoot': OS < 10 %, 'sse': |sse| < 5 %} as spec.spec_checks,
        from stepinfo(None, source) and sse(setpoint, source); all False if the run diverged."""
        setpoint = _check_setpoint(setpoint)
        y = self.displacement(source)
        stable = bool(np.all(np.isfinite(y)))
        info = self.stepinfo(None, source) if stable else nan_stepinfo()
        return spec_checks(stable, info, self.sse(setpoint, source) if stable else math.nan)

    def meets_spec(self, setpoint: float, source: str = 'truth') -> bool:
        """True when every check of spec_checks(setpoint) holds."""
        return all(self.spec_checks(setpoint, source).values())


def _check_setpoint(setpoint) -> float:
    try:
        value = float(setpoint)
    except (TypeError, ValueError):
        raise ValueError(f'setpoint must be a number (m), got {setpoint!r}') from None
    if not math.isfinite(value) or value == 0.0:
        raise ValueError(f'setpoint must be a finite, non-zero displacement (m), got {setpoint!r}')
    return value


def tick_samples(n_steps: int, decimation: int) -> np.ndarray:
    """The controller-tick samples whose answers drive the plant: 0, D, ... < n_steps."""
    return np.arange(0, n_steps, decimation, dtype=np.int64)


def first_by_sample(rows):
    """{sample: row} keeping the first row of each sample (re-published duplicates dropped)."""
    out = {}
    for row in rows:
        out.setdefault(row[0], row)
    return out


def assemble_run(*, states, encoders, commands, n_steps: int, decimation: int, rate: float,
                 encoder_resolution: float, wall_time: float = math.nan, settings=None,
                 dropped: int = 0) -> RigRun:
    """A RigRun from the recorded rows.

    states: (sample, position tuple, velocity tuple, voltage, current, commanded, timed_out);
    encoders: (sample, counts tuple); commands: (sample, voltage). Duplicates (a re-published
    sample and its second answer) keep the first. dropped: encoder samples the plant left out on
    purpose (drop_probability; never a tick's, which it sends with the counts the controller
    holds): up to that many missing samples between ticks are held counts, not a lost run.
    Raises RigError naming what is missing."""
    st = first_by_sample(states)
    enc = first_by_sample(encoders)
    cmd = first_by_sample(commands)
    samples = range(n_steps + 1)
    missing = [k for k in samples if k not in st]
    if missing:
        raise RigError(f'the plant gave no ground truth for {len(missing)} sample(s), first {missing[0]} '
                       f'(of 0..{n_steps})')
    unsent = [k for k in samples if k not in enc]
    if unsent and (len(unsent) > dropped or any(k % decimation == 0 for k in unsent)):
        raise RigError(f'the run lost {len(unsent)} encoder sample(s) on the wire, first {unsent[0]} '
                       f'(of 0..{n_steps})')
    for k in unsent:                   # sample 0 is a tick's: k - 1 exists
        enc[k] = (k, enc[k - 1][1])
    ticks = tick_samples(n_steps, decimation)
    missing = [int(k) for k in ticks if int(k) not in cmd]
    if missing:
        raise RigError(f'no MotorCommand recorded for {len(missing)} controller tick(s), first sample '
                       f'{missing[0]}')
    rows = [st[k] for k in samples]
    positions = np.array([r[1] for r in rows], dtype=float)
    velocities = np.array([r[2] for r in rows], dtype=float)
    return RigRun(
        t=np.arange(n_steps + 1) / float(rate),
        positions=positions, velocities=velocities,
        counts=np.array([enc[k][1] for k in samples], dtype=np.int64),
        voltage=np.array([r[3] for r in rows], dtype=float),
        current=np.array([r[4] for r in rows], dtype=float),
        commanded=np.array([r[5] for r in rows], dtype=float),
        timed_out=np.array([r[6] for r in rows], dtype=bool),
        encoder_received=np.isin(np.arange(n_steps + 1), unsent, invert=True),
        commands=np.array([cmd[int(k)][1] for k in ticks], dtype=float),
        tick_samples=ticks, encoder_resolution=float(encoder_resolution), rate=float(rate),
        controller_rate=float(rate) / decimation, wall_time=float(wall_time), settings=dict(settings or {}))


class Watch:
    """The lockstep handshake as seen on the wire, for the silent-controller check.

    seen_tick(k, now) when the plant publishes a controller-tick sample; answered(k) when a
    MotorCommand for sample k goes by. stalled(now, timeout) -> the tick sample waited for
    longer than `timeout` s (wall), or None."""

    def __init__(self, decimation: int, n_steps: int):
        self.decimation = decimation
        self.n_steps = n_steps
        self.waiting = None            # tick sample published and not yet answered
        self.since = 0.0
        self.last_answered = None
        self.first_seen = None         # wall time of the first encoder sample (the plant started)

    def seen_encoder(self, sample: int, now: float) -> None:
        if self.first_seen is None:
            self.first_seen = now
        if sample % self.decimation or sample > self.n_steps:
            return                     # (a last sample on a tick is answered too: the plant waits for it)
        if self.last_answered is not None and sample <= self.last_answered:
            return                     # a re-published sample already answered
        if self.waiting != sample:
            self.waiting, self.since = sample, now

    def answered(self, sample: int) -> None:
        if self.last_answered is None or sample > self.last_answered:
            self.last_answered = sample
        if self.waiting is not None and sample == self.waiting:
            self.waiting = None

    def stalled(self, now: float, timeout: float):
        if self.waiting is not None and now - self.since > timeout:
            return self.waiting
        return None
