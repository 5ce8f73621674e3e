"""`flexcart demo` (what `make demo` runs): design -> predict -> run the node graph -> analyse.

1. Robust gain design on the batched core (`flexcart design`): the gain pair meeting the spec
   on the largest share of Monte Carlo samples of the rig's parameters.
2. For a small step (inside the range where the PD stays below +-5 V) and a large one (well
   beyond it): the linear prediction, the offline rig simulation, and a lockstep run of the
   real node graph (plant, controller, recorder as separate processes) recorded to a bag.
3. Each bag analysed like `flexcart analyze`; a side-by-side table; the lockstep run compared
   sample for sample with the offline rig; figures and the HTML report written to --out.
"""
from __future__ import annotations

import math
import shutil
import time
from pathlib import Path

import numpy as np

from . import common
from flexcart_core.pd import DEFAULT_TAU
from flexcart_core.errors import FlexcartError


def register(sub) -> None:
    p = sub.add_parser('demo', help='the closed-loop demo: design gains, run the node graph, analyse the bags',
                       description='Design PD gains (robust, on the batched core), predict a small and a large '
                                   'step with the linear loop, run each through the ROS node graph in lockstep '
                                   '(recorded to a bag), analyse the bags, print the side-by-side table and write '
                                   'figures and the HTML report.')
    p.add_argument('--out', metavar='DIR', default='demo-output', help='output folder (default ./demo-output; '
                                                                       'replaced on each run)')
    common.add_params_args(p, carts=False)
    p.add_argument('--small', type=float, default=0.01, help='small step (m, default 0.01: no saturation)')
    p.add_argument('--large', type=float, default=0.1, help='large step (m, default 0.1: saturates at +-5 V)')
    p.add_argument('--duration', type=float, default=6.0, help='simulated seconds per run (default 6)')
    p.add_argument('--samples', type=int, default=200, help='Monte Carlo samples of the robust design (default 200)')
    common.add_gain_args(p, required=False, help_suffix=': skip the design and use these gains (with the other)')
    p.add_argument('--storage', choices=['mcap', 'sqlite3'], default='mcap', help='rosbag2 storage of the bags (default mcap)')
    p.add_argument('--no-report', action='store_true', help='skip the HTML report')
    p.set_defaults(func=run)


def _check(args, params):
    common.check_gains(args)
    for name in ('small', 'large', 'duration'):
        common.check_finite(f'--{name}', getattr(args, name))
    for name in ('small', 'large'):
        v = getattr(args, name)
        if not 0 < abs(v) < params.travel / 2:
            raise FlexcartError(f'--{name} must be non-zero and within the half travel {params.travel / 2} m, got {v}')
    if not 1.0 <= args.duration <= 600.0:
        raise FlexcartError(f'--duration must be within 1..600 s, got {args.duration}')
    if not 1 <= args.samples <= 1_000_000:     # as design's
        raise FlexcartError(f'--samples must be between 1 and 1000000, got {args.samples}')


def _gains(args, params, out, summary) -> tuple[float, float]:
    """Step 1: the robust design's gains (its figure to out), or the gains given."""
    if args.kp is not None:
        print(f'[1/4] gains given: kp = {args.kp:g} V/m, kd = {args.kd:g} V*s/m', flush=True)
        return args.kp, args.kd
    from flexcart_core import model
    from flexcart_core.robust import design_gains
    from flexcart_core.scan.grid import DESIGN_KD, DESIGN_KP, grid
    from ..plots.design import design_figure
    print(f'[1/4] robust gain design: {args.samples} Monte Carlo samples of the rig '
          '(masses +-10 %, Kf +-10 %, Bf +-20 %, Ra +-10 %) on a 101 x 101 gain grid ...', flush=True)
    num, den = model.g1_coefficients(params)
    design = design_gains(num, den, params, grid(DESIGN_KP),
                          grid(DESIGN_KD), samples=args.samples, seed=0)
    if design.kp is None:
        raise FlexcartError('the design found no gain pair meeting the spec on this rig; see flexcart scan')
    d = design.summary()
    summary['design'] = d
    design_figure(design, out / 'robust_region.png')
    print(f'      chosen kp = {design.kp:g} V/m, kd = {design.kd:g} V*s/m: meets the spec on '
          f'{100 * design.best_share:.1f} % of the samples; nominal Ts = {design.nominal_settling_time:.4f} s, '
          f'OS = {design.nominal_overshoot:.3f} %; {d["nominal_feasible_count"]} nominal-feasible grid points, '
          f'{d["robust_feasible_count"]} robust-feasible', flush=True)
    return design.kp, design.kd


def _step(label: str, r: float, kp: float, kd: float, args, params, out) -> dict:
    """Steps 2-3 for one step: linear prediction, offline rig, the node graph in lockstep, its bag analysed."""
    from flexcart_core.simulate import simulate
    from ..analysis import analyze_run
    from ..bags import load_run
    from ..graph.launcher import run_graph
    from ..plots.signals import write_result_figure, write_run_figure
    print(f'[2/4] {label} step {r:g} m: linear prediction and offline rig simulation ...', flush=True)
    linear = simulate(params, kp, kd, setpoint=r, duration=args.duration, fidelity='linear')
    rig = simulate(params, kp, kd, setpoint=r, duration=args.duration, fidelity='rig')
    bag = out / 'bags' / f'{label}_step'
    print(f'[3/4] {label} step {r:g} m: node graph in lockstep (plant, controller, recorder) -> {bag} ...',
          flush=True)
    result = run_graph(kp, kd, r, args.duration, mode='lockstep', bag=bag, params_file=args.params,
                       progress=False, log_dir=out / 'logs' / label, storage=args.storage)
    if not result.ok:
        raise FlexcartError(f'{label}-step run failed: {result.failed}: {result.message}')
    data = load_run(bag)
    recorded = analyze_run(data, r, params)
    write_run_figure(data, r, params, linear, out)
    write_result_figure(rig, out / f'{label}_step_rig_sim.png', title=f'offline rig simulation, {r:g} m step')
    # Lockstep determinism made checkable: the recorded ground truth against the offline rig.
    samples = data.state['sample'].astype(int)
    ok = samples < rig.position.shape[0]
    diff = float(np.max(np.abs(data.state['position'][ok] - rig.position[samples[ok]])))
    n_enc = next((v for k, v in data.samples.items() if k.endswith('encoder')), 0)
    sim_wall = getattr(result, 'sim_wall_time', None) or result.wall_time
    print(f'      recorded {n_enc} encoder messages; {result.sim_time:g} simulated s in {sim_wall:.1f} s wall '
          f'from the first to the last sample ({result.sim_time / max(sim_wall, 1e-9):.1f}x real time; '
          f'{result.wall_time:.1f} s with start-up); '
          f'recorded vs offline rig simulation: max |diff| = {diff:.3g} m', flush=True)
    return {'setpoint': r, 'linear': linear.summary(), 'rig_sim': rig.summary(),
            'recorded': recorded, 'recorded_vs_rig_sim_max_abs_m': diff,
            'wall_time_s': result.wall_time, 'sim_time_s': result.sim_time, 'bag': str(bag)}


# The table's rows: (name, the linear loop's value, the recorded run's value) of a step's view.
ROWS = [('RiseTime (s)', lambda s: s['lin']['stepinfo']['RiseTime'], lambda s: s['rec']['stepinfo']['RiseTime']),
        ('SettlingTime (s)', lambda s: s['lin']['stepinfo']['SettlingTime'],
         lambda s: s['rec']['stepinfo']['SettlingTime']),
        ('Overshoot (%)', lambda s: s['lin']['stepinfo']['Overshoot'], lambda s: s['rec']['stepinfo']['Overshoot']),
        ('SSE (% of step)', lambda s: 100 * abs(s['lin']['sse']), lambda s: 100 * abs(s['rec']['sse'])),
        ('peak command (V)', lambda s: s['lin']['peak_command'], lambda s: s['rec']['peaks'].get('command')),
        ('peak motor voltage (V)', lambda s: s['lin']['peak_voltage'], lambda s: s['rec']['peaks']['voltage']),
        ('peak current (A)', lambda s: s['lin']['peak_current'], lambda s: s['rec']['peaks']['current']),
        ('peak power (W)', lambda s: s['lin']['peak_power'], lambda s: s['rec']['peaks']['power']),
        ('meets Ts < 5 s', lambda s: s['lin_spec']['settling'], lambda s: s['rec']['meets_spec']['settling']),
        ('meets OS < 10 %', lambda s: s['lin_spec']['overshoot'], lambda s: s['rec']['meets_spec']['overshoot']),
        ('meets SSE < 5 %', lambda s: s['lin_spec']['sse'], lambda s: s['rec']['meets_spec']['sse'])]


def _fmt(value, spec='.4g'):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return 'NaN'
    if isinstance(value, bool):
        return 'yes' if value else 'NO'
    return format(value, spec)


def _print_table(steps: dict, columns: dict, params) -> None:
    from flexcart_core.spec import spec_checks
    print('[4/4] results (passive cart; stepinfo per MATLAB: 2 % band, 10-90 % rise; SSE from the last 1 %)\n')
    views = {label: {'lin': col['linear'], 'rec': col['recorded'],
                     'lin_spec': spec_checks(True, col['linear']['stepinfo'], col['linear']['sse'])}
             for label, col in columns.items()}
    headers = []
    for label, r in steps.items():
        headers += [f'{label} {r:g} m: linear', 'recorded graph']
    width = 24
    print(' ' * width + ''.join(f'{h:>22}' for h in headers))
    for name, lin_fn, rec_fn in ROWS:
        cells = []
        for label in steps:
            for fn in (lin_fn, rec_fn):
                try:
                    value = fn(views[label])
                except (KeyError, TypeError):
                    value = None
                cells.append(_fmt(value))
        print(f'{name:<{width}}' + ''.join(f'{c:>22}' for c in cells))
    print()
    for label, col in columns.items():
        notes = []
        if col['rig_sim']['saturated']:
            notes.append(f'the +-{params.voltage_limit:g} V supply saturates')
        if col['rig_sim']['over_current']:
            notes.append(f'the current exceeds the recommended {params.max_current:g} A')
        if col['recorded'].get('end_stop_samples'):
            notes.append(f'{col["recorded"]["end_stop_samples"]} samples at an end stop')
        print(f'{label} step: ' + ('; '.join(notes) if notes else 'linear range: no saturation, current below 1 A'))


def _write_report(args, params, kp, kd, tau, out) -> str:
    from .. import report
    print('\nwriting the HTML report (Part 1, Part 2, the ladder with the lockstep graph rung, Q5) ...', flush=True)
    ctx = report.ReportContext(params, kp=kp, kd=kd, tau=tau, step_size=args.large)
    # The report's ladder runs rung 5 (the graph in lockstep, deterministic) for both steps;
    # rung 6 (realtime) depends on the machine's load: `flexcart ladder` runs it.
    ctx.cache['ladder_graph'] = 'lockstep'
    ctx.cache['ladder_steps'] = (args.small, args.large)
    path = report.write_report(out, ctx)
    print(f'report: {path}')
    return str(path)


# Written first into the output folder: a folder holding it (or an earlier demo's demo.json) is a
# demo's, and the next demo may replace it; any other folder with files in it is refused.
MARKER = '.flexcart-demo'


def fresh_output_dir(out: Path) -> Path:
    """`out`, emptied when an earlier demo wrote it, with bags/ and the marker; FlexcartError for a
    file or a folder holding files no demo wrote (they are never removed)."""
    if out.is_file() or (out.exists() and not out.is_dir()):
        raise FlexcartError(f'--out {out} is a file: give a folder')
    if out.is_dir() and any(out.iterdir()):
        if not ((out / MARKER).exists() or (out / 'demo.json').is_file()):
            first = sorted(p.name for p in out.iterdir())[0]
            raise FlexcartError(f'--out {out} holds files no demo wrote (e.g. {first}): give a new or empty folder')
        shutil.rmtree(out)
    try:
        (out / 'bags').mkdir(parents=True, exist_ok=True)
        (out / MARKER).write_text('written by flexcart demo; the next demo replaces this folder\n')
    except OSError as exc:
        raise FlexcartError(f'cannot write --out {out}: {exc.strerror}') from None
    return out


def run(args) -> int:
    params = common.params_from_args(args)
    _check(args, params)
    out = fresh_output_dir(Path(args.out).resolve())
    t_start = time.monotonic()
    summary = {'params_file': str(args.params or 'rig.yaml (shipped)')}
    kp, kd = _gains(args, params, out, summary)
    summary['kp'], summary['kd'] = kp, kd
    tau = DEFAULT_TAU
    kick = (kp + kd / tau)
    print(f'      the PD asks about (Kp + Kd/tau) r = {kick:.0f} V per metre of step at once: '
          f'+-{params.voltage_limit:g} V is reached above {1000 * params.voltage_limit / kick:.1f} mm', flush=True)
    steps = {'small': args.small, 'large': args.large}
    columns = {label: _step(label, r, kp, kd, args, params, out) for label, r in steps.items()}
    summary['steps'] = columns
    _print_table(steps, columns, params)
    if not args.no_report:
        summary['report'] = _write_report(args, params, kp, kd, tau, out)
    common.write_json(out / 'demo.json', summary)
    print(f'figures, bags and demo.json in {out}  ({time.monotonic() - t_start:.0f} s)')
    return 0
