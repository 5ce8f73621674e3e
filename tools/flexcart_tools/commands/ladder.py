"""`flexcart ladder`: one step through rungs of increasing fidelity, a table and an overlay figure."""
from __future__ import annotations

import math
import sys

from . import common
from flexcart_core.errors import FlexcartError


def register(sub) -> None:
    p = sub.add_parser(
        'ladder', help='the ladder of fidelity: linear loop -> sampled -> quantized/saturated -> end stops -> ROS graph',
        description='Run the same PD step through (1) the continuous linear loop, (2) the sampled PD with ZOH, '
                    '(3) + D/A and encoder quantization and the +-5 V supply, (4) + end stops and the motor '
                    'current check, (5) the ROS node graph in lockstep and (6) in realtime, for a small and a '
                    'large step; print one table of stepinfo and peak current per rung and write overlay '
                    'figures. --remedy adds the standard remedy (derivative on the measurement + reference '
                    'rate limit / prefilter) through the same rungs.')
    common.add_controller_args(p)
    p.add_argument('--setpoint', type=float, nargs='+', metavar='R', default=[0.01, 0.1],
                   help='step size(s) of the passive cart (m); default a small and a large step: 0.01 0.1')
    p.add_argument('--duration', type=float, default=6.0, help='simulated time per run (s, default 6)')
    common.add_rate_args(p)
    p.add_argument('--graph', choices=['none', 'lockstep', 'all'], default='all',
                   help="graph rungs to run: 'all' (5 lockstep and 6 realtime, default), 'lockstep' or 'none'")
    p.add_argument('--remedy', action='store_true',
                   help='also run the remedy: derivative on the measurement + reference shaping')
    p.add_argument('--remedy-only', action='store_true', help='run only the remedy variant')
    p.add_argument('--rate-limit', type=float, default=0.2, metavar='M_PER_S',
                   help='remedy reference rate limit (m/s, default 0.2; 0 for none)')
    p.add_argument('--prefilter-tau', type=float, default=0.0, metavar='S',
                   help='remedy reference prefilter time constant (s, default 0 = none)')
    common.add_params_args(p)
    p.add_argument('--out', metavar='DIR', help='write ladder_*.png, ladder.json and the graph bags into DIR')
    p.add_argument('--json', action='store_true', help='print one JSON object {"rungs": [...]} on stdout')
    p.set_defaults(func=run)


def _check(args) -> None:
    common.check_controller_args(args)
    common.check_node_gains(args)
    for r in args.setpoint:
        if not math.isfinite(r) or r == 0:
            raise FlexcartError(f'--setpoint values must be finite and non-zero, got {r}')
    if not (math.isfinite(args.duration) and 0 < args.duration <= 600):
        raise FlexcartError(f'--duration must be in (0, 600] s, got {args.duration}')
    for name in ('rate_limit', 'prefilter_tau'):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0):
            raise FlexcartError(f'--{name.replace("_", "-")} must be >= 0 (0 = none), got {v}')
    common.check_rates(args)
    common.check_run_length(args)


def run(args) -> int:
    from ..graph.ladder_graph import run_ladder
    from ..plots.ladder import write_ladder_figure

    _check(args)
    params = common.params_from_args(args)
    remedy = None
    if args.remedy or args.remedy_only:
        remedy = {'derivative_on': 'measurement', 'rate_limit': args.rate_limit or None,
                  'prefilter_tau': args.prefilter_tau or None}
    out = common.make_out_dir(args.out) if args.out else None
    show = (lambda msg: print(f'ladder: {msg}', file=sys.stderr)) if not args.json else None
    rungs = run_ladder(params, args.kp, args.kd, setpoints=tuple(args.setpoint), duration=args.duration,
                       tau=args.tau, pd_form=args.pd_form, plant_rate=args.plant_rate,
                       controller_rate=args.controller_rate, graph=args.graph, remedy=remedy,
                       include_designed=not args.remedy_only, bag_dir=(out / 'bags') if out else None,
                       params_file=args.params, progress=show)
    figures = []
    if out is not None:
        for variant, tag in (('as designed', 'designed'), ('remedy', 'remedy')):
            if any(g.variant == variant for g in rungs):
                path = out / f'ladder_{tag}.png'
                write_ladder_figure(rungs, path, variant)
                figures.append(str(path))
    doc = {'kp': args.kp, 'kd': args.kd, 'tau': args.tau, 'pd_form': args.pd_form, 'duration': args.duration,
           'remedy': remedy, 'rungs': [g.row() for g in rungs], 'figures': figures}
    if out is not None:
        common.write_json(out / 'ladder.json', doc)
    if args.json:
        common.print_json(doc)
        return 0
    print_table(doc)
    return 0


def _f(v, fmt):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return '-'
    return format(v, fmt)


def print_table(doc: dict) -> None:
    print(f"ladder of fidelity: Kp = {doc['kp']:g} V/m, Kd = {doc['kd']:g} V*s/m, tau = {doc['tau']:g} s, "
          f"{doc['pd_form']}")
    if doc['remedy']:
        rm = doc['remedy']
        print(f"remedy: derivative on the measurement, rate limit {rm['rate_limit'] or 'none'} m/s, "
              f"prefilter tau {rm['prefilter_tau'] or 'none'} s")
    head = (f"{'variant':12s} {'step m':>7s} {'#':>1s} {'rung':38s} {'rise s':>7s} {'settle s':>8s} "
            f"{'OS %':>6s} {'SSE %':>6s} {'Ipk A':>6s} {'Vcmd V':>7s} {'Ppk W':>6s} flags")
    print(head)
    print('-' * len(head))
    for g in doc['rungs']:
        if g['status'] != 'ok':
            print(f"{g['variant']:12s} {g['setpoint']:7.3g} {g['rung']:1d} {g['name']:38s} "
                  f"{g['status']}: {g['note']}")
            continue
        info = g['stepinfo']
        flags = []
        if g['saturated']:
            flags.append('sat')
        if g['over_current']:
            flags.append(f">1A {g['time_over_current'] * 1e3:.0f}ms")
        if g['reached_end_stop']:
            flags.append('stop')
        if 'equals_offline_rig' in g:
            flags.append('==rung4' if g['equals_offline_rig'] else
                         f"!=rung4 (dx {g['max_position_diff_vs_rung4']:.2g} m, "
                         f"{g.get('command_timed_out_samples', 0)} timed-out samples)")
        if g.get('command_start_time'):
            flags.append(f"t=0 at first command (+{g['command_start_time']:.3f} s)")
        if 'matches_offline_rig' in g:
            flags.append(f"dx vs rung4 {g['max_position_diff_vs_rung4']:.2g} m")
        print(f"{g['variant']:12s} {g['setpoint']:7.3g} {g['rung']:1d} {g['name']:38s} "
              f"{_f(info['RiseTime'], '7.3f')} {_f(info['SettlingTime'], '8.3f')} {_f(info['Overshoot'], '6.2f')} "
              f"{_f(100 * g['sse'] if g['sse'] is not None else None, '6.2f')} {_f(g['peak_current'], '6.3f')} "
              f"{_f(g['peak_command'], '7.2f')} {_f(g['peak_power'], '6.2f')} {' '.join(flags)}")
    for f in doc['figures']:
        print(f'figure: {f}')
