"""`flexcart analyze BAG`: step metrics, spec check, peaks and figures of a recorded run."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .errors import FlexcartError


def register(subparsers) -> None:
    p = subparsers.add_parser('analyze', help='stepinfo, spec check and figures of a recorded bag',
                              description='Analyse a bag recorded by `flexcart run`: stepinfo of the passive '
                                          'cart from the encoder counts and from ground truth, SSE, spec check, '
                                          'peak voltage/current/power, samples per topic, figures.')
    p.add_argument('bag', help='bag directory')
    p.add_argument('--setpoint', type=float, help='step (m) if the bag does not say (default: from the bag)')
    p.add_argument('--params', metavar='FILE', help='rig parameters for the linear prediction (default: the '
                                                    "bag's, else the shipped rig.yaml)")
    p.add_argument('--out', metavar='DIR', help='write figures (PNG) into DIR')
    p.add_argument('--json', action='store_true', help='print one JSON object on stdout')
    p.set_defaults(func=run)


def analyze_run(data, setpoint: float, params=None) -> dict:
    """Figures of a RunData (bags.load_run). Times in s, positions in m, SI throughout."""
    from .closedloop import spec_checks
    from .stepinfo import sampled_stepinfo
    res = data.meta_float('encoder_resolution', params.encoder_resolution if params else 2.275e-5)
    enc, st = data.encoder, data.state
    y_enc = enc['counts'][:, -1] * res
    x_true = st['position'][:, -1]
    y_true = x_true - x_true[0] if st['sample'][0] == 0 else x_true - x_true[0]
    out = {'setpoint': setpoint, 'samples': dict(data.samples), 'complete': data.complete,
           'problems': list(data.problems), 'duration': float(st['t'][-1])}
    for name, t, y in (('encoder', enc['t'], y_enc), ('ground_truth', st['t'], y_true)):
        if t.size < 2:
            raise FlexcartError(f'bag {data.path}: fewer than 2 {name} samples')
        info = sampled_stepinfo(t, y, y_initial=0.0)
        tail = max(1, int(round(0.01 * y.size)))
        y_final = float(np.mean(y[-tail:]))
        sse = (setpoint - y_final) / setpoint if setpoint else float('nan')
        out[name] = {'stepinfo': info, 'sse': sse, 'final_value': y_final,
                     'meets_spec': spec_checks(True, info, sse)}
    # The keys of `closed-loop`: the measured (encoder) view is the one the spec is judged on.
    out['stepinfo'] = out['encoder']['stepinfo']
    out['sse'] = out['encoder']['sse']
    out['meets_spec'] = out['encoder']['meets_spec']
    out['peaks'] = {'voltage': float(np.max(np.abs(st['voltage']))),
                    'current': float(np.max(np.abs(st['current']))),
                    'power': float(np.max(np.abs(st['power'])))}
    if data.command is not None and data.command['voltage'].size:
        out['peaks']['command'] = float(np.max(np.abs(data.command['voltage'])))
    out['end_stop_samples'] = int(np.count_nonzero(st['at_end_stop'].any(axis=1)))
    out['timed_out_samples'] = int(np.count_nonzero(st['timed_out'][1:]))
    out['rejected_commands'] = int(st['rejected'][-1])
    return out


def linear_prediction(data, setpoint: float, params):
    """The continuous linear loop for the bag's gains (flexcart_tools.simulate), or None."""
    try:
        from .simulate import simulate
    except ImportError:
        return None
    m = data.meta
    try:
        kp, kd = float(m['kp']), float(m['kd'])
    except (KeyError, ValueError):
        return None
    duration = float(data.state['t'][-1])
    if not duration > 0:
        return None
    try:
        return simulate(params, kp, kd, setpoint=setpoint, duration=duration, fidelity='linear',
                        tau=data.meta_float('tau', 0.005), pd_form=m.get('pd_form', 'filtered-derivative'),
                        plant_rate=data.meta_float('plant_rate', 1000.0),
                        derivative_on=m.get('derivative_on', 'error'),
                        initial_position=data.state['position'][0])
    except (ValueError, TypeError):
        return None


def plot_run(data, summary: dict, prediction, out_dir: Path, params) -> list[Path]:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    out_dir.mkdir(parents=True, exist_ok=True)
    st, enc = data.state, data.encoder
    res = data.meta_float('encoder_resolution', params.encoder_resolution)
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    x0 = st['position'][0]
    n = st['position'].shape[1]
    for i in range(n):
        label = 'active cart 0 (truth)' if i == 0 else ('passive cart (truth)' if i == n - 1 else f'cart {i}')
        axes[0].plot(st['t'], st['position'][:, i] - x0[i], label=label)
    axes[0].plot(enc['t'], enc['counts'][:, -1] * res, lw=0.8, drawstyle='steps-post', label='passive cart (encoder)')
    if prediction is not None:
        axes[0].plot(prediction.t, prediction.position[:, -1] - prediction.position[0, -1], 'k--', lw=0.9,
                     label='passive cart, linear prediction')
        axes[0].plot(prediction.t, prediction.position[:, 0] - prediction.position[0, 0], ':', color='0.4', lw=0.9,
                     label='active cart, linear prediction')
    axes[0].axhline(summary['setpoint'], color='k', ls=':', lw=0.8)
    axes[0].set_ylabel('displacement (m)')
    axes[0].legend(loc='best', fontsize=8)
    axes[1].plot(st['t'], st['voltage'], label='motor voltage')
    if data.command is not None:
        axes[1].plot(data.command['t'], data.command['voltage'], lw=0.6, color='0.5', label='commanded')
    axes[1].set_ylabel('voltage (V)')
    axes[1].legend(loc='best', fontsize=8)
    axes[2].plot(st['t'], st['current'])
    axes[2].axhline(params.max_current, color='r', ls='--', lw=0.8)
    axes[2].axhline(-params.max_current, color='r', ls='--', lw=0.8)
    axes[2].set_ylabel('current (A)')
    axes[3].plot(st['t'], st['power'])
    axes[3].set_ylabel('power (W)')
    axes[3].set_xlabel('time (s)')
    fig.suptitle(f'recorded run {data.path.name}')
    fig.tight_layout()
    path = out_dir / f'{data.path.name}_run.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def run(args) -> int:
    from flexcart_plant.params import load_params
    from .bags import load_run
    from .common import print_json
    data = load_run(args.bag)
    setpoint = args.setpoint if args.setpoint is not None else data.meta_float('setpoint')
    if setpoint is None or not math.isfinite(setpoint) or setpoint == 0:
        raise FlexcartError(f'bag {args.bag} does not record a non-zero setpoint; pass --setpoint')
    params_file = args.params or data.meta.get('params_file') or None
    if params_file and not Path(params_file).is_file():
        params_file = None
    n_carts = data.state['position'].shape[1]
    params = load_params(params_file, n_carts=n_carts)
    summary = analyze_run(data, setpoint, params)
    figures = []
    if args.out:
        prediction = linear_prediction(data, setpoint, params)
        figures = plot_run(data, summary, prediction, Path(args.out), params)
        summary['prediction'] = 'linear' if prediction is not None else None
    summary['figures'] = [str(f) for f in figures]
    if args.json:
        print_json(summary)
        return 0
    print(f'bag {data.path}: ' + ', '.join(f'{k} {v}' for k, v in data.samples.items())
          + ('' if data.complete else '  (not closed by the recorder)'))
    for problem in data.problems:
        print(f'  warning: {problem}')
    for name in ('encoder', 'ground_truth'):
        s = summary[name]
        info = s['stepinfo']
        ms = s['meets_spec']
        print(f'{name:13s} Ts {info["SettlingTime"]:.3f} s  OS {info["Overshoot"]:.2f} %  '
              f'Tr {info["RiseTime"]:.3f} s  sse {100 * s["sse"]:.2f} %  meets spec: '
              + ('yes' if all(ms.values()) else 'no (' + ', '.join(k for k, v in ms.items() if not v) + ')'))
    pk = summary['peaks']
    print(f'peaks: |V| {pk["voltage"]:.3f} V  |I| {pk["current"]:.3f} A  |P| {pk["power"]:.3f} W'
          + (f'  |command| {pk["command"]:.3f} V' if 'command' in pk else ''))
    for f in figures:
        print(f'figure: {f}')
    return 0
