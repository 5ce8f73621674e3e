"""`flexcart analyze BAG`: step metrics, spec check, peaks and figures of a recorded run."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from flexcart_core.errors import FlexcartError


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
    from flexcart_core.spec import spec_checks, steady_state_error
    from flexcart_core.stepinfo import sampled_stepinfo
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
        sse = steady_state_error(setpoint, y_final)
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


# ------------------------------------------------------------------------------ safety (issue 13)
# Self-contained: reads only RunData fields (encoder/state/command arrays, meta, path).
MAX_SPEED = 10.0          # m/s: faster than any cart of the rig can move (0.6 m/s at 5 V)
JUMP_MARGIN = 50          # counts beyond MAX_SPEED between two samples (noise, quantization)
REST_SPEED = 1e-3         # m/s: below this on every cart the carts are "at rest"


def implausible_reasons(data, travel: float = 0.814) -> list[str]:
    """Why the bag cannot be a record of the rig ([] when it can): figures from it would be
    nonsense. Encoder counts beyond the travel or jumping faster than a cart can move, encoder
    sample numbers beyond the plant's, plant_state stamps out of order."""
    reasons = []
    res = data.meta_float('encoder_resolution', 2.275e-5)
    rate = data.meta_float('plant_rate', 1000.0)
    enc, st = data.encoder, data.state
    if enc is not None and enc['sample'].size:
        counts = enc['counts']
        far = np.abs(counts).max() * res
        if far > travel:
            reasons.append(f'encoder counts up to {int(np.abs(counts).max())} ({far:.3g} m from the start; '
                           f'the travel is {travel:g} m)')
        if counts.shape[0] > 1:
            dk = np.diff(enc['sample']).astype(float)
            jump = np.abs(np.diff(counts, axis=0)).max(axis=1)
            limit = MAX_SPEED * dk / rate / res + JUMP_MARGIN
            bad = np.nonzero(jump > limit)[0]
            if bad.size:
                i = int(bad[0])
                reasons.append(f'encoder jumps {int(jump[i])} counts in {int(dk[i])} sample(s) at sample '
                               f'{int(enc["sample"][i + 1])} ({bad.size} such jumps; a cart moves at most '
                               f'{limit[i]:.0f} counts at {MAX_SPEED:g} m/s)')
        if st is not None and st['sample'].size and enc['sample'][-1] > st['sample'][-1] + 1:
            reasons.append(f'encoder sample numbers up to {int(enc["sample"][-1])}, the plant reached '
                           f'{int(st["sample"][-1])}')
    if st is not None and st['sample'].size > 1 and np.any(np.diff(st['stamp']) < 0):
        reasons.append('plant_state stamps go backwards')
    return reasons


def safety_report(data) -> dict:
    """Refused commands (PlantState counters), the applied command's age, commands stamped outside
    the run, and the fault the launcher recorded (flexcart_fault.yaml beside the metadata): which
    node, how it ended, when, and when the plant reached 0 V and the carts came to rest."""
    import yaml
    st, cmd = data.state, data.command
    out = {'foreign_commands': int(st['foreign'][-1]) if 'foreign' in st else 0,
           'implausible_commands': int(st['implausible'][-1]) if 'implausible' in st else 0}
    age = st.get('command_age')
    if age is not None and np.isfinite(age).any():
        a = age[np.isfinite(age)]
        out['command_age'] = {'p50': float(np.percentile(a, 50)), 'p99': float(np.percentile(a, 99)),
                              'max': float(a.max())}
    if cmd is not None and cmd['t'].size and st['t'].size:
        # A minute off the run: no clock of this host (the recorder writes such messages at the
        # last sane bag time, the plant refuses them).
        outside = (cmd['t'] < -60.0) | (cmd['t'] > st['t'][-1] + 60.0)
        out['commands_stamped_outside_run'] = int(np.count_nonzero(outside))
    try:
        fault = yaml.safe_load((Path(data.path) / 'flexcart_fault.yaml').read_text())
    except (OSError, yaml.YAMLError):
        fault = None
    if not isinstance(fault, dict):
        out['fault'] = None
        return out
    t0_ns = int(st['stamp'][0]) - int(round(st['t'][0] * 1e9))
    f = {'node': fault.get('node'), 'how': fault.get('how'), 'detected_at': None, 'last_command_at': None,
         'zero_volts_at': None, 'time_to_zero_volts': None, 'at_rest_at': None}
    if fault.get('mode') == 'realtime' and fault.get('detected_unix_ns'):
        f['detected_at'] = (int(fault['detected_unix_ns']) - t0_ns) * 1e-9   # bag time (system clock)
    before = cmd['t'] if cmd is not None else np.array([])
    if f['detected_at'] is not None:
        before = before[before <= f['detected_at'] + 0.05]
    if before.size:
        f['last_command_at'] = float(before.max())
        after = (st['t'] > f['last_command_at']) & st['timed_out'] & (st['voltage'] == 0.0)
        if after.any():
            i = int(np.argmax(after))
            f['zero_volts_at'] = float(st['t'][i])
            f['time_to_zero_volts'] = f['zero_volts_at'] - f['last_command_at']
            still = np.abs(st['velocity'][i:]).max(axis=1) < REST_SPEED
            # at rest from the first sample after which every sample is below REST_SPEED
            moving = np.nonzero(~still)[0]
            j = 0 if moving.size == 0 else int(moving[-1]) + 1
            if j < still.size:
                f['at_rest_at'] = float(st['t'][i + j])
    out['fault'] = f
    return out


def print_safety(report: dict) -> None:
    if report['foreign_commands'] or report['implausible_commands']:
        print(f'refused commands: {report["foreign_commands"]} from a source not owning the motor, '
              f'{report["implausible_commands"]} implausible (PlantState counters)')
    if report.get('commands_stamped_outside_run'):
        print(f'  warning: {report["commands_stamped_outside_run"]} motor_command messages stamped outside the run')
    if 'command_age' in report:
        a = report['command_age']
        print(f'applied command age: p50 {1e3 * a["p50"]:.2f} ms  p99 {1e3 * a["p99"]:.2f} ms  '
              f'max {1e3 * a["max"]:.2f} ms')
    f = report.get('fault')
    if f:
        def at(x):
            return 'n/a' if x is None else f'{x:.3f} s'
        print(f'FAULT: {f["node"]} {f["how"]}; detected at {at(f["detected_at"])}, its last command at '
              f'{at(f["last_command_at"])}; plant at 0 V at {at(f["zero_volts_at"])}'
              + (f' ({1e3 * f["time_to_zero_volts"]:.1f} ms after the last command)'
                 if f['time_to_zero_volts'] is not None else ' (not in the bag)')
              + f'; carts at rest (< {1e3 * REST_SPEED:g} mm/s) at {at(f["at_rest_at"])}')


def linear_prediction(data, setpoint: float, params):
    """The continuous linear loop for the bag's gains (flexcart_core.simulate), or None."""
    try:
        from flexcart_core.simulate import simulate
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
    from flexcart_core.params import load_params
    from ..bags import load_run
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
    reasons = implausible_reasons(data, params.travel)
    if reasons:
        raise FlexcartError(f'bag {data.path} is implausible, no figures: ' + '; '.join(reasons))
    summary = analyze_run(data, setpoint, params)
    summary['safety'] = safety_report(data)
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
    print_safety(summary['safety'])
    for f in figures:
        print(f'figure: {f}')
    return 0
