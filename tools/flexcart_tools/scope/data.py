"""The pure part of `flexcart scope`: what the scope keeps of the rig's samples (no rclpy).

The scope node takes every EncoderCounts and PlantState sample (1 kHz each) and hands them here.
This module

- decimates them for the page (`Decimator`: one point per `period` of run time, the first
  sample of each bucket, forwarded at once), and gives each page the newest sample as well
  (`ScopeData.page_points`), so a trace ends where the rig is now,
- follows the latest step of the setpoint at the full rate (`LiveStep`: MATLAB stepinfo of the
  samples since the step, the SSE and the spec check of `spec.spec_checks`, recomputed
  whenever asked, so it updates as the response settles),
- says when the supply saturates, the current passes the recommendation or a cart is at an end
  stop (`ScopeData.notes`), from every sample (a 1 ms saturation is never decimated away).

Time is *run time*: sample index / plant rate (s since the plant's sample 0), the same in
lockstep and realtime. Positions are the encoder's (counts * resolution, m from the start-up
position): what the controller sees and what the setpoint is measured from.
"""
from __future__ import annotations

import collections
import math
import threading
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from flexcart_core.spec import SPEC_OVERSHOOT, SPEC_SETTLING_TIME, SPEC_SSE, spec_checks, steady_state_error
from flexcart_core.stepinfo import FIELDS, nan_stepinfo, sampled_stepinfo

POSITION_COLUMNS = ('t', 'active', 'passive', 'setpoint', 'wall')
ELECTRIC_COLUMNS = ('t', 'commanded', 'voltage', 'current')
SETTLED_HOLD = 1.0        # s inside the band after SettlingTime before a step counts as settled
BACKFILL = 2.0            # s of full-rate samples kept to start a step that is learnt late
MAX_STEP_SAMPLES = 600_000   # 10 min at 1 kHz; later samples of one step are not added
HISTORY = 60.0            # s of decimated points kept for the pages (the longest window)
RUN_START_GRACE = 0.05    # s: a run first heard this early still gets its own step from t = 0


class Decimator:
    """At most one output point per `period` (s of run time): the first sample of each bucket.

    `add(t, values)` returns the point (t, values) when `t` opens a new bucket, at once (a
    page sees a sample as soon as it arrives, not one bucket later), else None. Samples older
    than the current bucket (out of order) are dropped. What a decimated trace can miss (a
    1 ms saturation or end-stop contact) the notes catch: `ScopeData` checks every sample.
    """

    def __init__(self, period: float):
        if not period > 0:
            raise ValueError(f'decimation period must be > 0 s, got {period!r}')
        self.period = float(period)
        self._bucket = None

    def add(self, t: float, values: tuple):
        bucket = math.floor(t / self.period)
        if self._bucket is not None and bucket <= self._bucket:
            return None
        self._bucket = bucket
        return (t, values)

    def reset(self) -> None:
        self._bucket = None


class LiveStep:
    """The step response of the passive cart since the latest setpoint change, at full rate.

    start(t0, y0, r): a step from y0 (the position at t0) to the setpoint r. add(t, y) for each
    sample after it. info() computes, from the samples so far:
      stepinfo   MATLAB stepinfo (`stepinfo.sampled_stepinfo`, y_initial = y0, y_final the
                 mean of the last 1 % of the samples), times from t0
      sse        (r - y_final) / (r - y0), a fraction of the step (as `flexcart analyze`)
      meets_spec spec.spec_checks: SettlingTime < 5 s, Overshoot < 10 %, |SSE| < 5 %
      settled    the response has stayed in the 2 % band for SETTLED_HOLD s after SettlingTime
                 (until then every figure is provisional and may still change)
    """

    def __init__(self):
        self.t0 = self.y0 = self.r = None
        self._start_arrays()

    def _start_arrays(self) -> None:
        # Samples in numpy arrays grown by doubling: info() works on views of them. (Python lists
        # made info() convert every sample since the step at each call: 45-84 ms after 10 min at
        # 1 kHz, 5 times a second, on the page's server loop; 12-16 ms so.)
        self._t = np.empty(1024)
        self._y = np.empty(1024)
        self._n = 0
        self._info = None            # (samples, info) of the last info() computed

    @property
    def active(self) -> bool:
        return self.t0 is not None

    def start(self, t0: float, y0: float, r: float) -> None:
        self.t0, self.y0, self.r = float(t0), float(y0), float(r)
        self._start_arrays()

    def add(self, t: float, y: float) -> None:
        n = self._n
        if self.t0 is None or t < self.t0 or n >= MAX_STEP_SAMPLES:
            return
        if n and t <= self._t[n - 1]:
            return
        if n == self._t.size:
            more = min(n, MAX_STEP_SAMPLES - n)
            self._t = np.concatenate((self._t, np.empty(more)))
            self._y = np.concatenate((self._y, np.empty(more)))
        self._t[n] = t
        self._y[n] = y
        self._n = n + 1

    def info(self) -> dict:
        n = self._n
        if self._info is not None and self._info[0] == n:
            return self._info[1]            # no sample since: the same figures
        out = {'active': self.active, 't0': self.t0, 'from': self.y0, 'to': self.r,
               'elapsed': float(self._t[n - 1] - self.t0) if n else 0.0, 'samples': n,
               'stepinfo': nan_stepinfo(), 'sse': math.nan, 'final_value': math.nan,
               'meets_spec': {'settling': False, 'overshoot': False, 'sse': False},
               'settled': False, 'spec_met': False}
        if not self.active or n < 2 or self.r == self.y0:
            return out
        t = self._t[:n] - self.t0
        y = self._y[:n]
        tail = max(1, int(round(0.01 * y.size)))
        y_final = float(np.mean(y[-tail:]))
        info = sampled_stepinfo(t, y, y_initial=self.y0, y_final=y_final)
        sse = steady_state_error(self.r, y_final, self.y0)
        ts = info['SettlingTime']
        settled = bool(math.isfinite(ts) and t[-1] - ts >= SETTLED_HOLD)
        meets = spec_checks(True, info, sse)
        out.update(stepinfo=info, sse=sse, final_value=y_final, meets_spec=meets, settled=settled,
                   spec_met=bool(all(meets.values())))
        self._info = (n, out)
        return out


class PageCursor(NamedTuple):
    """Where a page's reader stands (`ScopeData.page_points`): decimated points taken, the run
    time of the last point it was given, and the run it belongs to (`ScopeData.resets`)."""
    count: int = 0
    last_t: float = -math.inf
    resets: int = 0


@dataclass
class Limits:
    """What the notes compare with (the rig's parameters)."""
    voltage_limit: float = 5.0    # V, motor input range
    max_current: float = 1.0      # A, recommended maximum
    encoder_resolution: float = 2.275e-5   # m/count


SATURATED, OVER_CURRENT, END_STOP = 1, 2, 4
NOTE_TEXT = {SATURATED: 'the supply saturates: motor voltage at the ±{v:g} V limit',
             OVER_CURRENT: 'motor current above the {i:g} A recommendation',
             END_STOP: 'a cart is at an end stop'}


class ScopeData:
    """Everything the page shows, fed sample by sample, read in decimated batches.

    Thread-safe: the ROS thread feeds (`on_encoder`, `on_state`, `set_setpoint`), the web
    server reads (`points_since`, `step_info`, `notes`).
    """

    def __init__(self, *, period: float = 0.01, plant_rate: float = 1000.0, limits: Limits | None = None,
                 window: float = 10.0):
        self.lock = threading.Lock()
        self.limits = limits or Limits()
        self.plant_rate = float(plant_rate)
        self.window = float(window)
        self.pos_dec = Decimator(period)
        self.el_dec = Decimator(period)
        self.step = LiveStep()
        self.setpoint = math.nan          # in effect now (m from start-up)
        self._changes: collections.deque = collections.deque(maxlen=64)   # (t, r) setpoint changes
        self._recent: collections.deque = collections.deque()            # (t, y passive), BACKFILL s
        self._pending_step = None         # (t_change, r): a step whose start sample is not seen yet
        # Decimated points, kept for HISTORY s so that every page (and a page opened late) gets
        # them: each reader keeps its own cursor (`points_since`).
        self._rows = {'positions': collections.deque(maxlen=int(HISTORY / period) + 1),
                      'electric': collections.deque(maxlen=int(HISTORY / period) + 1)}
        self._count = {'positions': 0, 'electric': 0}
        # The newest sample of each kind, decimated or not: a page's trace ends with it.
        self._newest = {'positions': None, 'electric': None}
        self._flag_times = {f: -math.inf for f in NOTE_TEXT}   # run time a flag was last seen
        self.latest_t = -math.inf
        self.latest_wall = math.nan       # header stamp (s) of the latest sample
        self.first_sample = None          # index of the first sample seen since the last reset
        self.samples_seen = 0
        self.resets = 0

    # ------------------------------------------------------------------ feeding
    def _check_restart(self, sample: int) -> None:
        # A sample before the latest: a new plant run; forget the old one. Not only sample 0
        # again: it comes best effort, and a scope left running across runs that missed it took
        # the new run's samples for stale ones until it passed the old run's end. (A lockstep
        # plant re-publishes its latest sample, never an earlier one.)
        if self.first_sample is not None and sample / self.plant_rate < self.latest_t:
            self.pos_dec.reset()
            self.el_dec.reset()
            self.step = LiveStep()
            self._recent.clear()
            self._changes.clear()
            self._pending_step = None
            self._flag_times = {f: -math.inf for f in NOTE_TEXT}
            for rows in self._rows.values():
                rows.clear()
            self._newest = {'positions': None, 'electric': None}
            self.first_sample = None
            self.latest_t = -math.inf
            self.resets += 1

    def on_encoder(self, sample: int, stamp: float, counts) -> None:
        """One EncoderCounts sample: index, header stamp (s), counts per cart."""
        with self.lock:
            self._check_restart(sample)
            t = sample / self.plant_rate
            res = self.limits.encoder_resolution
            active, passive = counts[0] * res, counts[-1] * res
            if self.first_sample is None:
                self.first_sample = sample
                if sample / self.plant_rate <= RUN_START_GRACE and math.isfinite(self.setpoint):
                    # The run's own step: from the start-up position to the setpoint, at t = 0.
                    self.step.start(0.0, 0.0, self.setpoint)
                    self._changes.append((0.0, self.setpoint))
            self.samples_seen += 1
            self.latest_t = max(self.latest_t, t)
            self.latest_wall = stamp
            self._recent.append((t, passive))
            while self._recent and self._recent[0][0] < t - BACKFILL:
                self._recent.popleft()
            if self._pending_step is not None and t >= self._pending_step[0]:
                self._start_step(*self._pending_step)
            self.step.add(t, passive)
            point = self.pos_dec.add(t, (active, passive, self._setpoint_at(t), stamp))
            if point is not None:
                self._emit('positions', point)
            newest = self._newest['positions']
            if newest is None or t > newest[0]:
                self._newest['positions'] = (t, active, passive, stamp)   # setpoint: when read

    def on_state(self, sample: int, stamp: float, commanded: float, voltage: float, current: float,
                 at_end_stop: bool) -> None:
        """One PlantState sample: commanded and motor voltage (V), current (A), any cart at a stop."""
        with self.lock:
            t = sample / self.plant_rate
            lim = self.limits
            flags = 0
            # The controller clips at the same limit, so "at the limit" (to a D/A step) is saturation.
            if abs(voltage) >= lim.voltage_limit * (1 - 1e-3) or abs(commanded) >= lim.voltage_limit * (1 - 1e-6):
                flags |= SATURATED
            if abs(current) > lim.max_current:
                flags |= OVER_CURRENT
            if at_end_stop:
                flags |= END_STOP
            for f in NOTE_TEXT:
                if flags & f:
                    self._flag_times[f] = t
            point = self.el_dec.add(t, (commanded, voltage, current))
            if point is not None:
                self._emit('electric', point)
            newest = self._newest['electric']
            if newest is None or t > newest[0]:
                self._newest['electric'] = (t, commanded, voltage, current)

    def set_setpoint(self, r: float, t_change: float | None = None) -> None:
        """The controller's setpoint is now r (m); t_change: run time of the change, if known.

        A changed value starts a new step at t_change (or at the latest sample), from the
        passive cart's position there. The first value learnt only sets the setpoint."""
        with self.lock:
            r = float(r)
            if not math.isfinite(r):
                return
            old = self.setpoint
            self.setpoint = r
            if self.latest_t == -math.inf:
                return                  # no sample yet: sample 0 starts the run's step to r
            if not math.isfinite(old):
                self._changes.append((self.latest_t, r))   # learnt mid-run: no step seen
                return
            if old == r:
                return
            t = self.latest_t if t_change is None or not math.isfinite(t_change) else float(t_change)
            if t <= self.latest_t:
                self._start_step(t, r)
            else:
                self._pending_step = (t, r)
            self._changes.append((t, r))

    def _start_step(self, t: float, r: float) -> None:
        self._pending_step = None
        before = [y for (ts, y) in self._recent if ts < t]
        y0 = before[-1] if before else (self._recent[0][1] if self._recent else 0.0)
        self.step.start(t, y0, r)
        for ts, y in self._recent:
            if ts >= t:
                self.step.add(ts, y)

    def _setpoint_at(self, t: float) -> float:
        for tc, r in reversed(self._changes):
            if tc <= t:
                return r
        return self.setpoint if not self._changes else math.nan

    def _emit(self, kind: str, point) -> None:
        t, values = point
        self._rows[kind].append((t,) + tuple(float(v) for v in values))
        self._count[kind] += 1

    # ------------------------------------------------------------------ reading
    def points_since(self, kind: str, cursor: int) -> tuple[dict, int]:
        """The decimated points of `kind` ('positions' | 'electric') after `cursor`, as columns.

        Returns (columns, new cursor); cursor 0 gets everything still kept (HISTORY s)."""
        with self.lock:
            picked, total = self._rows_after(kind, cursor)
        return _columns(kind, picked), total

    def _rows_after(self, kind: str, count: int) -> tuple[list, int]:
        # The decimated rows of `kind` after the first `count` ever emitted (those still kept).
        rows, total = self._rows[kind], self._count[kind]
        new = min(total - count, len(rows))
        return ([rows[-i] for i in range(new, 0, -1)] if new > 0 else []), total

    def page_points(self, kind: str, cursor: PageCursor = PageCursor()) -> tuple[dict, PageCursor]:
        """What a page adds to its trace of `kind`: the decimated points after `cursor`, then the
        newest sample if it is newer than those (so the trace ends where the rig is now, not
        at the start of the current decimation period, up to `period` earlier), as columns in
        increasing run time. A newest sample given to a page is not a decimated point: the
        decimated points after it are the ones newer than it (a page's points stay in order,
        none twice). Returns (columns, new cursor); PageCursor() gets everything still kept."""
        with self.lock:
            last_t = cursor.last_t if cursor.resets == self.resets else -math.inf   # a new run
            rows, total = self._rows_after(kind, cursor.count)
            picked = [r for r in rows if r[0] > last_t]
            if picked:
                last_t = picked[-1][0]
            newest = self._newest[kind]
            if newest is not None and newest[0] > last_t:
                if kind == 'positions':
                    t, active, passive, stamp = newest
                    newest = (t, active, passive, self._setpoint_at(t), stamp)
                picked.append(tuple(float(v) for v in newest))
                last_t = newest[0]
            resets = self.resets
        return _columns(kind, picked), PageCursor(total, last_t, resets)

    def step_info(self) -> dict:
        with self.lock:
            return self.step.info()

    def notes(self, window: float | None = None) -> list[str]:
        """Notes for what happened within the last `window` s of run time (saturation, current,
        stops); default: the scope's window. A page passes its own."""
        window = self.window if window is None else window
        with self.lock:
            out = []
            for flag, text in NOTE_TEXT.items():
                seen = self._flag_times[flag]
                if seen > -math.inf and self.latest_t - seen <= window:
                    # Last seen to 0.1 s: the text changes only when it happens again.
                    out.append(text.format(v=self.limits.voltage_limit, i=self.limits.max_current)
                               + f' (last at t = {seen:.1f} s)')
            return out


def _columns(kind: str, rows: list) -> dict:
    """Rows of `kind` as the page's columns (name -> list)."""
    names = POSITION_COLUMNS if kind == 'positions' else ELECTRIC_COLUMNS
    return {c: [r[j] for r in rows] for j, c in enumerate(names)}


def format_step_info(info: dict) -> list[tuple[str, str]]:
    """Rows (label, text) of a LiveStep.info() for the page, units included."""
    si = info['stepinfo']

    def num(v, unit, scale=1.0, fmt='{:.3f}'):
        return (fmt.format(v * scale) + unit) if v is not None and math.isfinite(v) else '—'
    ms = info['meets_spec']
    mark = {True: 'yes', False: 'no'}
    return [
        ('step', f'{num(info["from"], " m", fmt="{:.4f}")} → {num(info["to"], " m", fmt="{:.4f}")} '
                 f'at t = {num(info["t0"], " s", fmt="{:.2f}")}' if info['active'] else 'none seen yet'),
        ('RiseTime', num(si['RiseTime'], ' s')),
        ('SettlingTime', num(si['SettlingTime'], ' s') + f'  (< {SPEC_SETTLING_TIME:g} s: {mark[ms["settling"]]})'),
        ('Overshoot', num(si['Overshoot'], ' %', fmt='{:.2f}') + f'  (< {SPEC_OVERSHOOT:g} %: {mark[ms["overshoot"]]})'),
        ('SSE', num(info['sse'], ' %', 100.0, '{:.2f}') + f'  (< {100 * SPEC_SSE:g} %: {mark[ms["sse"]]})'),
        ('spec', ('met' if info['spec_met'] else 'not met') + ('' if info['settled'] else ' (settling…)')),
    ]


__all__ = ['Decimator', 'LiveStep', 'ScopeData', 'PageCursor', 'Limits', 'format_step_info', 'FIELDS',
           'POSITION_COLUMNS', 'ELECTRIC_COLUMNS']
