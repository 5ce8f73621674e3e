"""The ladder of fidelity: the same PD step through models of increasing realism.

Rungs (each a SimResult of the same step, same gains):
    1  continuous linear loop                      simulate_linear (exact, no limits)
    2  sampled PD + zero-order hold                 Rig + DiscretePD in lockstep, no quantization,
                                                    no saturation, no end stops
    3  + D/A and encoder quantization, +-5 V        as 2 with the Q4's 12-bit D/A, the encoder
                                                    counts and the supply limit
    4  + end stops, motor current check             the full rig = simulate(fidelity='rig'); the
                                                    1 A recommended current is checked (the
                                                    armature current is modelled in every rung)
    5  ROS graph, lockstep                          plant node + controller node + recorder as
                                                    processes, from the bag
    6  ROS graph, realtime                          the same on wall-clock timers
Rungs 1-4 are numerics and live here; rungs 5-6 run the node graph, so the tools run them
(flexcart_tools.graph.ladder_graph, handed to `run_ladder` as `graph_rung`). Rungs 3 and 4
coincide unless a cart reaches a stop; rung 5 must equal rung 4 sample for sample
(`equals_offline_rig`). Rungs 5-6 are listed as 'not run' (with the reason) when the graph is not
asked for or cannot run; they are never filled with offline results.

The remedy variant: derivative on the measurement (no derivative kick at the setpoint step)
plus a reference rate limit and/or prefilter (SetpointShaper), applied identically to every rung.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .params import RigParams

from .simulate import SimResult, simulate_linear, simulate_rig

RUNG_NAMES = {
    1: 'continuous linear loop',
    2: 'sampled PD + ZOH',
    3: '+ D/A & encoder quantization, +-5 V',
    4: '+ end stops, motor current check',
    5: 'ROS graph, lockstep',
    6: 'ROS graph, realtime',
}


@dataclass
class Rung:
    number: int
    name: str
    variant: str                 # 'as designed' or 'remedy'
    setpoint: float
    status: str                  # 'ok', 'not run', 'failed'
    result: SimResult | None = None
    note: str = ''
    wall_time: float = math.nan
    extra: dict = field(default_factory=dict)

    def row(self) -> dict:
        """JSON-ready summary (no time series)."""
        out = {'rung': self.number, 'name': self.name, 'variant': self.variant, 'setpoint': self.setpoint,
               'status': self.status, 'note': self.note, 'wall_time': self.wall_time}
        r = self.result
        if r is not None:
            out.update({
                'stepinfo': r.stepinfo(),
                'stepinfo_encoder': r.stepinfo('encoder') if r.counts is not None else None,
                'sse': r.sse,
                'peak_current': r.peak_current,
                'peak_power': r.peak_power,
                'peak_voltage': r.peak_voltage,
                'peak_command': r.peak_command,
                'saturated': r.saturated,
                'over_current': r.over_current,
                'time_over_current': float(np.sum(np.abs(r.current) > r.max_current) * (r.t[1] - r.t[0])),
                'reached_end_stop': r.reached_end_stop,
                'samples': int(r.t.size),
            })
        else:
            out.update({'stepinfo': None, 'peak_current': None})
        out.update(self.extra)
        return out


def _offline(number: int, params: RigParams, kp, kd, setpoint, duration, common: dict) -> SimResult:
    if number == 1:
        return simulate_linear(params, kp, kd, setpoint=setpoint, duration=duration, tau=common['tau'],
                               pd_form=common['pd_form'], plant_rate=common['plant_rate'],
                               derivative_on=common['derivative_on'], rate_limit=common['rate_limit'],
                               prefilter_tau=common['prefilter_tau'])
    switches = {2: dict(dac_quantization=False, saturation=False, end_stops=False, encoder_quantization=False),
                3: dict(end_stops=False),
                4: {}}[number]
    return simulate_rig(params, kp, kd, setpoint=setpoint, duration=duration, tau=common['tau'],
                        pd_form=common['pd_form'], plant_rate=common['plant_rate'],
                        controller_rate=common['controller_rate'], derivative_on=common['derivative_on'],
                        rate_limit=common['rate_limit'], prefilter_tau=common['prefilter_tau'], **switches)


def compare_runs(a: SimResult, b: SimResult) -> dict:
    """Sample-for-sample comparison of two rig-like runs (positions, currents, counts, commands)."""
    T = min(a.t.size, b.t.size)
    same_length = a.t.size == b.t.size
    pos = float(np.max(np.abs(a.position[:T] - b.position[:T])))
    cur = float(np.max(np.abs(a.current[:T] - b.current[:T])))
    counts_equal = (a.counts is not None and b.counts is not None
                    and bool(np.array_equal(a.counts[:T], b.counts[:T])))
    cmd = float(np.max(np.abs(a.command[:T - 1] - b.command[:T - 1]))) if T > 1 else 0.0
    identical = same_length and pos == 0.0 and cur == 0.0 and counts_equal and cmd == 0.0
    return {'identical': identical, 'same_length': same_length, 'max_position_diff': pos,
            'max_current_diff': cur, 'max_command_diff': cmd, 'counts_equal': counts_equal}


def run_ladder(params: RigParams, kp: float, kd: float, setpoints=(0.01, 0.1), duration: float = 6.0, *,
               tau: float = 0.005, pd_form: str = 'filtered-derivative', plant_rate: float = 1000.0,
               controller_rate: float = 500.0, remedy: dict | None = None, include_designed: bool = True,
               progress=None, graph_rung=None) -> list[Rung]:
    """All rungs for every setpoint, the designed law and (if `remedy`) the remedy variant.

    graph_rung(number, variant, setpoint, settings, rung4) -> Rung | None runs rung 5 or 6 (the
    node graph; settings: the variant's tau, pd_form, rates, derivative_on, shaping; rung4: the
    offline rig to compare with); None, or no graph_rung, lists the rung as not run."""
    variants = []
    base = {'tau': tau, 'pd_form': pd_form, 'plant_rate': plant_rate, 'controller_rate': controller_rate}
    if include_designed:
        variants.append(('as designed', dict(base, derivative_on='error', rate_limit=None, prefilter_tau=None)))
    if remedy is not None:
        variants.append(('remedy', dict(base, derivative_on=remedy.get('derivative_on', 'measurement'),
                                        rate_limit=remedy.get('rate_limit'),
                                        prefilter_tau=remedy.get('prefilter_tau'))))
    rungs: list[Rung] = []
    for variant, common in variants:
        for r in setpoints:
            offline = {}
            for number in (1, 2, 3, 4):
                if progress:
                    progress(f'rung {number} ({variant}, step {r:g} m)')
                t0 = time.perf_counter()
                offline[number] = _offline(number, params, kp, kd, r, duration, common)
                rungs.append(Rung(number, RUNG_NAMES[number], variant, float(r), 'ok', result=offline[number],
                                  wall_time=time.perf_counter() - t0))
            # 3 and 4 differ only by the end stops: identical unless a cart reached one.
            rungs[-2].extra['equals_rung4'] = compare_runs(offline[3], offline[4])['identical']
            for number in (5, 6):
                rung = graph_rung(number, variant, float(r), common, offline[4]) if graph_rung else None
                rungs.append(rung or Rung(number, RUNG_NAMES[number], variant, float(r), 'not run',
                                          note='graph rungs not asked for (--graph)'))
    return rungs
