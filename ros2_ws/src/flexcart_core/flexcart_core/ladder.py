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
                                                    processes (launcher.run_graph), from the bag
    6  ROS graph, realtime                          the same on wall-clock timers
Rungs 3 and 4 coincide unless a cart reaches a stop; rung 5 must equal rung 4 sample for sample
(`equals_offline_rig`). Rungs 5-6 are skipped (status 'not run', with the reason) when the
graph is not asked for or cannot run; they are never filled with offline results.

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
GRAPH_CHOICES = ('none', 'lockstep', 'all')
DEFAULT_REMEDY = {'derivative_on': 'measurement', 'rate_limit': 0.2, 'prefilter_tau': None}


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


def controller_node_supports_shaping() -> bool:
    """Whether the installed pd_controller declares the reference-shaping parameters.

    ROS 2 silently ignores overrides of undeclared parameters, so passing them to a node that
    does not know them would run the unshaped law while the ladder claims otherwise.
    """
    import importlib.util
    spec = importlib.util.find_spec('flexcart_controller.pd_node')
    if spec is None or not spec.origin:
        return False
    text = open(spec.origin).read()
    return "'rate_limit'" in text and "'prefilter_tau'" in text


def load_graph_run(bag, params: RigParams, setpoint: float, plant_rate: float, settings: dict) -> SimResult:
    """A recorded graph run (rosbag2 bag of the recorder) as a SimResult ('graph' fidelity).

    Arrays are indexed by plant sample (PlantState.sample); command[k] is the command the plant
    applied over step k -> k+1 (PlantState.commanded_voltage of sample k+1). The bag is read by
    bags.load_run, the one reader of recorder bags.
    """
    from flexcart_tools.bags import load_run
    data = load_run(bag, need=('flexcart_msgs/msg/PlantState',))
    st = data.state
    samples = st['sample']
    n = params.n_carts
    T = samples.size
    applied_cmd = st['commanded_voltage']
    command = np.append(applied_cmd[1:], applied_cmd[-1])
    counts = np.zeros((T, n), dtype=np.int64)
    encoder_samples = 0
    if data.encoder is not None:
        enc = data.encoder
        encoder_samples = int(enc['sample'].size)
        # Samples without an encoder message (dropped) keep 0 counts, as before.
        where = np.searchsorted(samples, enc['sample'])
        ok = (where < T) & (samples[np.minimum(where, T - 1)] == enc['sample'])
        counts[where[ok]] = enc['counts'][ok]
    timed_out = int(np.count_nonzero(st['timed_out'] & (samples > 0)))
    position = st['position'].reshape(T, n)
    return SimResult(
        fidelity='graph', t=samples / plant_rate, position=position, velocity=st['velocity'].reshape(T, n),
        current=st['current'], voltage=st['voltage'], power=st['power'], command=command,
        reference=np.full(T, float(setpoint)), setpoint=float(setpoint), initial_position=position[0].copy(),
        voltage_limit=params.voltage_limit, max_current=params.max_current, travel=params.travel, counts=counts,
        at_end_stop=st['at_end_stop'].reshape(T, n),
        settings=dict(settings, encoder_resolution=params.encoder_resolution,
                      samples_lost=int(samples[-1] + 1 - T), encoder_samples=encoder_samples,
                      command_timed_out_samples=timed_out))


def _graph_rung(number, params, kp, kd, setpoint, duration, common, variant, bag_dir,
                params_file=None) -> Rung:
    mode = 'lockstep' if number == 5 else 'realtime'
    name = RUNG_NAMES[number]
    shaping = common['rate_limit'] is not None or common['prefilter_tau'] is not None
    controller_args = {}
    if shaping:
        if not controller_node_supports_shaping():
            return Rung(number, name, variant, setpoint, 'not run',
                        note='the pd_controller node has no rate_limit/prefilter_tau parameters')
        if common['rate_limit'] is not None:
            controller_args['rate_limit'] = float(common['rate_limit'])
        if common['prefilter_tau'] is not None:
            controller_args['prefilter_tau'] = float(common['prefilter_tau'])
    try:
        from flexcart_tools.graph.launcher import run_graph
    except ImportError as exc:
        return Rung(number, name, variant, setpoint, 'not run', note=f'launcher not available ({exc})')
    import tempfile
    from pathlib import Path
    from .errors import FlexcartError
    root = Path(bag_dir) if bag_dir else Path(tempfile.mkdtemp(prefix='flexcart-ladder-'))
    root.mkdir(parents=True, exist_ok=True)
    tag = f"{mode}_{'remedy' if variant == 'remedy' else 'designed'}_{setpoint:g}".replace('.', 'p').replace('-', 'm')
    bag = root / tag
    suffix = 1
    while bag.exists():
        bag = root / f'{tag}_{suffix}'
        suffix += 1
    # Lockstep must not give up on a slow controller start (a loaded machine takes seconds to
    # start rclpy); the plant's default 1 s wall would run the first samples at 0 V.
    plant_args = {'lockstep_timeout': 60.0} if mode == 'lockstep' else {}
    t0 = time.perf_counter()
    try:
        run = run_graph(kp, kd, setpoint, duration, mode=mode, bag=bag, params_file=params_file,
                        n_carts=params.n_carts, tau=common['tau'], pd_form=common['pd_form'],
                        derivative_on=common['derivative_on'], plant_rate=common['plant_rate'],
                        controller_rate=common['controller_rate'], controller_args=controller_args,
                        plant_args=plant_args, progress=False)
    except FlexcartError as exc:
        return Rung(number, name, variant, setpoint, 'failed', note=str(exc), wall_time=time.perf_counter() - t0)
    wall = time.perf_counter() - t0
    if not run.ok:
        return Rung(number, name, variant, setpoint, 'failed', note=f'{run.failed}: {run.message}', wall_time=wall)
    settings = dict(common, kp=kp, kd=kd, mode=mode, bag=str(bag))
    result = load_graph_run(bag, params, setpoint, common['plant_rate'], settings)
    start = _first_command_time(result)
    if mode == 'realtime' and start:
        # In realtime the plant runs (at 0 V, carts at rest) until the controller's first command
        # arrives; the step starts then. Put t = 0 there so stepinfo compares with rungs 1-5.
        result = _from_sample(result, int(np.flatnonzero(result.command != 0.0)[0]))
    return Rung(number, name, variant, setpoint, 'ok', result=result, wall_time=wall,
                extra={'bag': str(bag), 'sim_wall_ratio': run.sim_time / run.wall_time if run.wall_time else None,
                       'samples_lost': result.settings['samples_lost'],
                       # when the first non-zero command reached the motor (s): the controller's start-up
                       # delay in realtime; 0 in lockstep
                       'command_start_time': start,
                       # samples the plant ran at 0 V because no command came in time (it should be 0)
                       'command_timed_out_samples': result.settings['command_timed_out_samples']})


def _from_sample(result: SimResult, k0: int) -> SimResult:
    """The run from sample k0 on, with t shifted so that t = 0 at k0."""
    import dataclasses
    cut = {}
    for f in dataclasses.fields(result):
        v = getattr(result, f.name)
        if isinstance(v, np.ndarray) and v.shape[:1] == result.t.shape and f.name != 'initial_position':
            cut[f.name] = v[k0:]
    cut['t'] = result.t[k0:] - result.t[k0]
    return dataclasses.replace(result, **cut)


def _first_command_time(result: SimResult) -> float | None:
    nz = np.flatnonzero(result.command != 0.0)
    return float(result.t[nz[0]]) if nz.size else None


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
               controller_rate: float = 500.0, graph: str = 'all', remedy: dict | None = None,
               include_designed: bool = True, bag_dir=None, params_file=None, progress=None) -> list[Rung]:
    """All rungs for every setpoint, the designed law and (if `remedy`) the remedy variant."""
    if graph not in GRAPH_CHOICES:
        raise ValueError(f'graph must be one of {", ".join(GRAPH_CHOICES)}, got {graph!r}')
    variants = []
    base = {'tau': tau, 'pd_form': pd_form, 'plant_rate': plant_rate, 'controller_rate': controller_rate}
    if include_designed:
        variants.append(('as designed', dict(base, derivative_on='error', rate_limit=None, prefilter_tau=None)))
    if remedy is not None:
        variants.append(('remedy', dict(base, derivative_on=remedy.get('derivative_on', 'measurement'),
                                        rate_limit=remedy.get('rate_limit'),
                                        prefilter_tau=remedy.get('prefilter_tau'))))
    graph_rungs = {'none': (), 'lockstep': (5,), 'all': (5, 6)}[graph]
    rungs: list[Rung] = []
    for variant, common in variants:
        for r in setpoints:
            offline = {}
            for number in (1, 2, 3, 4):
                if progress:
                    progress(f'rung {number} ({variant}, step {r:g} m)')
                t0 = time.perf_counter()
                res = _offline(number, params, kp, kd, r, duration, common)
                offline[number] = res
                rungs.append(Rung(number, RUNG_NAMES[number], variant, float(r), 'ok', result=res,
                                  wall_time=time.perf_counter() - t0))
                if number == 3:
                    rung3 = rungs[-1]
            # 3 and 4 differ only by the end stops: identical unless a cart reached one.
            rung3.extra['equals_rung4'] = compare_runs(offline[3], offline[4])['identical']
            for number in (5, 6):
                if number not in graph_rungs:
                    rungs.append(Rung(number, RUNG_NAMES[number], variant, float(r), 'not run',
                                      note='graph rungs not asked for (--graph)'))
                    continue
                if progress:
                    progress(f'rung {number} ({variant}, step {r:g} m): running the node graph')
                rung = _graph_rung(number, params, kp, kd, float(r), duration, common, variant, bag_dir, params_file)
                if rung.result is not None:
                    cmp = compare_runs(rung.result, offline[4])
                    key = 'equals_offline_rig' if number == 5 else 'matches_offline_rig'
                    rung.extra[key] = cmp['identical']
                    rung.extra['max_position_diff_vs_rung4'] = cmp['max_position_diff']
                rungs.append(rung)
    return rungs


def plot_ladder(rungs: list[Rung], path, variant: str) -> None:
    """Overlay of the rungs of one variant: passive-cart position, motor voltage, current; one column per step."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    chosen = [g for g in rungs if g.variant == variant and g.result is not None]
    steps = sorted({g.setpoint for g in chosen}, key=abs)
    if not steps:
        return
    fig, axes = plt.subplots(3, len(steps), figsize=(6.5 * len(steps), 9), squeeze=False)
    styles = {1: dict(color='k', lw=2.2, alpha=0.5), 2: dict(color='tab:blue', lw=1.4),
              3: dict(color='tab:orange', lw=1.2), 4: dict(color='tab:green', lw=1.0, ls='--'),
              5: dict(color='tab:red', lw=0.9, ls=':'), 6: dict(color='tab:purple', lw=0.9, ls='-.')}
    for j, r in enumerate(steps):
        for g in (g for g in chosen if g.setpoint == r):
            res = g.result
            lab = f'{g.number} {g.name}'
            axes[0, j].plot(res.t, res.position[:, -1], label=lab, **styles[g.number])
            axes[1, j].plot(res.t, res.voltage, **styles[g.number])
            axes[2, j].plot(res.t, res.current, **styles[g.number])
        lim = chosen[0].result.voltage_limit
        imax = chosen[0].result.max_current
        axes[1, j].axhline(lim, color='r', lw=0.6, ls='--')
        axes[1, j].axhline(-lim, color='r', lw=0.6, ls='--')
        vmax = max(np.max(np.abs(g.result.voltage)) for g in chosen if g.setpoint == r)
        axes[1, j].set_ylim(-min(1.1 * vmax, 6 * lim) - 0.2, min(1.1 * vmax, 6 * lim) + 0.2)
        axes[2, j].axhline(imax, color='r', lw=0.6, ls='--')
        axes[2, j].axhline(-imax, color='r', lw=0.6, ls='--')
        axes[0, j].set_title(f'step {r:g} m ({variant})')
        axes[0, j].set_ylabel('passive cart (m)')
        axes[1, j].set_ylabel('motor voltage (V)')
        axes[2, j].set_ylabel('current (A)')
        axes[0, j].set_xlabel('time (s)')
        axes[2, j].set_xlabel('time (s), first 0.3 s: where saturation acts')
        axes[0, j].legend(fontsize=7, loc='lower right')
        t_end = chosen[0].result.t[-1]
        axes[0, j].set_xlim(0, min(t_end, 3.0))
        for i in range(3):
            axes[i, j].grid(True, alpha=0.3)
        # The voltage and current differ between rungs in the first tenths of a second.
        for i in (1, 2):
            axes[i, j].set_xlim(0, min(t_end, 0.3))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
