"""`flexcart analyze BAG`: step metrics, spec check, peaks and figures of a recorded run."""
from __future__ import annotations

import math
from pathlib import Path

from flexcart_core.errors import FlexcartError

from . import common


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


def print_safety(report: dict) -> None:
    from ..analysis import REST_SPEED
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


REFUSAL_KEYS = ('refused_samples', 'implausible_samples', 'samples_from_another_plant')


def print_refused_samples(report: dict) -> None:
    """The encoder samples a controller refused (its diagnostics' last counts), when any."""
    for node, entry in sorted(report.items()):
        if entry.get('refused_samples'):
            print(f'refused encoder samples: {entry["refused_samples"]} by {node} ({entry.get("implausible_samples", 0)} '
                  f'implausible, {entry.get("samples_from_another_plant", 0)} from another plant)')


def print_deadlines(report: dict) -> None:
    """One line per node: its deadline-miss counters (totals of the run) and its scheduling."""
    for node, entry in sorted(report.items()):
        counts = [f'{v} {k.replace("_", " ")}' for k, v in entry.items()
                  if k not in ('reports', 'warnings', 'scheduling', 't') + REFUSAL_KEYS and isinstance(v, int)]
        print(f'deadlines {node}: ' + (', '.join(counts) or 'none counted')
              + (f'  [{entry["scheduling"]}]' if 'scheduling' in entry else ''))


def run(args) -> int:
    from flexcart_core.params import load_params
    from ..analysis import analyze_run, deadline_report, implausible_reasons, linear_prediction, safety_report
    from ..bags import load_run
    from ..plots.signals import write_run_figure
    from .common import print_json
    data = load_run(args.bag)
    setpoint = args.setpoint if args.setpoint is not None else data.meta_float('setpoint')
    if setpoint is None or not math.isfinite(setpoint) or setpoint == 0:
        raise FlexcartError(f'bag {args.bag} does not record a non-zero setpoint; pass --setpoint')
    params_file = args.params          # must exist (load_params says so)
    if params_file is None:            # the bag's own may be another machine's: then the shipped rig
        recorded = data.meta.get('params_file')
        params_file = recorded if recorded and Path(recorded).is_file() else None
    n_carts = data.state['position'].shape[1]
    params = load_params(params_file, n_carts=n_carts)
    reasons = implausible_reasons(data, params.travel)
    if reasons:
        raise FlexcartError(f'bag {data.path} is implausible, no figures: ' + '; '.join(reasons))
    summary = analyze_run(data, setpoint, params)
    summary['safety'] = safety_report(data)
    summary['deadlines'] = deadline_report(data)
    figures = []
    if args.out:
        out = common.make_out_dir(args.out)
        prediction = linear_prediction(data, setpoint, params)
        figures = write_run_figure(data, setpoint, params, prediction, out)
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
    print_refused_samples(summary['deadlines'])
    print_deadlines(summary['deadlines'])
    for f in figures:
        print(f'figure: {f}')
    return 0
