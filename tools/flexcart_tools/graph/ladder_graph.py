"""Rungs 5 and 6 of the ladder of fidelity (flexcart_core.ladder): the same step through the ROS
node graph (plant, controller and recorder as processes, launcher.run_graph), in lockstep and in
realtime, read back from the bag as a SimResult and compared with the offline rig (rung 4)."""
from __future__ import annotations

import dataclasses
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

from flexcart_core import ladder
from flexcart_core.errors import FlexcartError
from flexcart_core.ladder import RUNG_NAMES, Rung, compare_runs
from flexcart_core.params import RigParams
from flexcart_core.simulate import SimResult

from ..bags import load_run

GRAPH_CHOICES = ('none', 'lockstep', 'all')
GRAPH_RUNGS = {'none': (), 'lockstep': (5,), 'all': (5, 6)}


def run_ladder(params: RigParams, kp: float, kd: float, setpoints=(0.01, 0.1), duration: float = 6.0, *,
               graph: str = 'all', bag_dir=None, params_file=None, progress=None, **settings) -> list[Rung]:
    """flexcart_core.ladder.run_ladder with the graph rungs `graph` asks for ('none', 'lockstep':
    rung 5, 'all': 5 and 6); bags under bag_dir (default: a temporary folder). `settings`: the
    core run_ladder's keywords (tau, pd_form, rates, remedy, include_designed)."""
    if graph not in GRAPH_CHOICES:
        raise ValueError(f'graph must be one of {", ".join(GRAPH_CHOICES)}, got {graph!r}')
    runner = None
    if GRAPH_RUNGS[graph]:
        runner = partial(graph_rung, GRAPH_RUNGS[graph], params, kp, kd, duration, bag_dir=bag_dir,
                         params_file=params_file, progress=progress)
    return ladder.run_ladder(params, kp, kd, setpoints, duration, progress=progress, graph_rung=runner, **settings)


def graph_rung(numbers, params, kp, kd, duration, number, variant, setpoint, common, rung4, *, bag_dir=None,
               params_file=None, progress=None) -> Rung | None:
    """Rung `number` (5 lockstep, 6 realtime) if it is one of `numbers`, compared with rung 4."""
    if number not in numbers:
        return None
    if progress:
        progress(f'rung {number} ({variant}, step {setpoint:g} m): running the node graph')
    rung = _run_rung(number, params, kp, kd, setpoint, duration, common, variant, bag_dir, params_file)
    if rung.result is not None:
        cmp = compare_runs(rung.result, rung4)
        rung.extra['equals_offline_rig' if number == 5 else 'matches_offline_rig'] = cmp['identical']
        rung.extra['max_position_diff_vs_rung4'] = cmp['max_position_diff']
    return rung


def _bag_path(bag_dir, mode: str, variant: str, setpoint: float) -> Path:
    root = Path(bag_dir) if bag_dir else Path(tempfile.mkdtemp(prefix='flexcart-ladder-'))
    root.mkdir(parents=True, exist_ok=True)
    tag = f"{mode}_{'remedy' if variant == 'remedy' else 'designed'}_{setpoint:g}".replace('.', 'p').replace('-', 'm')
    bag = root / tag
    suffix = 1
    while bag.exists():
        bag = root / f'{tag}_{suffix}'
        suffix += 1
    return bag


def _run_rung(number, params, kp, kd, setpoint, duration, common, variant, bag_dir, params_file) -> Rung:
    from .launcher import run_graph
    mode = 'lockstep' if number == 5 else 'realtime'
    name = RUNG_NAMES[number]
    controller_args = {key: float(common[key]) for key in ('rate_limit', 'prefilter_tau') if common[key] is not None}
    bag = _bag_path(bag_dir, mode, variant, setpoint)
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


def load_graph_run(bag, params: RigParams, setpoint: float, plant_rate: float, settings: dict) -> SimResult:
    """A recorded graph run (rosbag2 bag of the recorder) as a SimResult ('graph' fidelity).

    Arrays are indexed by plant sample (PlantState.sample); command[k] is the command the plant
    applied over step k -> k+1 (PlantState.commanded_voltage of sample k+1). The bag is read by
    bags.load_run, the one reader of recorder bags.
    """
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


def _from_sample(result: SimResult, k0: int) -> SimResult:
    """The run from sample k0 on, with t shifted so that t = 0 at k0."""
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
