"""`flexcart report`: write the self-contained HTML design report (Part 1, Part 2 and Q5)."""
from __future__ import annotations

from . import common
from flexcart_core.errors import FlexcartError
from flexcart_core.scan.grid import DEFAULT_KD, DEFAULT_KP


def register(sub) -> None:
    p = sub.add_parser('report', help='write the HTML design report (Part 1, Part 2 and Q5 answered with figures)',
                       description='Write one self-contained HTML page (figures embedded) answering the '
                                   'questions of Part 1 (open loop), Part 2 (PD closed loop) and Q5 (longer chains) from the current '
                                   'parameters.')
    p.add_argument('--out', metavar='DIR', default='report', help='output folder (default: ./report)')
    common.add_params_args(p)
    common.add_controller_args(p, gains='optional', form_flag='--form')
    p.add_argument('--step', type=float, default=0.1, help='reference step of the closed-loop simulation (m, default 0.1)')
    p.add_argument('--plant', choices=['derived', 'seed'], default='derived',
                   help="G1 of the transfer-function sections: 'derived' from the parameters (default) or 'seed', "
                        "the seed's printed G1 (the time simulations always use the parameters)")
    p.add_argument('--scan-points', type=int, nargs=2, metavar=('NKP', 'NKD'), default=(401, 201),
                   help='grid of the gain-plane scan over Kp in [-200, 200] x Kd in [-10, 10] (default 401 201: '
                        'the grid of flexcart scan, steps 1 V/m and 0.1 V*s/m)')
    p.add_argument('--chain-points', type=int, nargs=2, metavar=('NKP', 'NKD'), default=(401, 201),
                   help='grid of the Q5 chain comparison over the same plane (default 401 201)')
    p.add_argument('--chain-carts', type=int, nargs='+', metavar='N', default=(2, 3, 4),
                   help='chain lengths compared in Q5 (default 2 3 4)')
    p.add_argument('--ladder-graph', choices=['none', 'lockstep', 'all'], default='none',
                   help="graph rungs of the ladder section: 'none' (default, offline rungs 1-4 only), "
                        "'lockstep' (+ rung 5) or 'all' (+ rungs 5 and 6; each runs the node graph)")
    p.set_defaults(func=run)


def run(args) -> int:
    from .. import report
    common.check_controller_args(args)
    common.check_node_gains(args)
    common.check_finite('--step', args.step)
    common.check_carts(args, common.MAX_TF_CARTS)        # every section but the simulations is a transfer function
    params = common.params_from_args(args)
    if not 0 < abs(args.step) < params.travel / 2:
        raise FlexcartError(f'--step must be non-zero and within the half travel {params.travel / 2} m, got {args.step}')
    if min(args.scan_points) < 2:
        raise FlexcartError(f'--scan-points needs at least 2 points per axis, got {args.scan_points}')
    common.check_grid_size(*args.scan_points)
    if min(args.chain_points) < 2:
        raise FlexcartError(f'--chain-points needs at least 2 points per axis, got {list(args.chain_points)}')
    common.check_grid_size(*args.chain_points)
    common.check_seed_plant(args.plant, params)
    if not all(1 <= n <= common.MAX_TF_CARTS for n in args.chain_carts):
        raise FlexcartError(f'--chain-carts must all be between 1 and {common.MAX_TF_CARTS}, got {list(args.chain_carts)} '
                            '(a transfer function of a longer chain loses its poles to round-off)')
    ctx = report.ReportContext(params, kp=args.kp, kd=args.kd, tau=args.tau, form=args.form, step_size=args.step,
                               plant=args.plant,
                               scan_kp=_grid(DEFAULT_KP, args.scan_points[0]),
                               scan_kd=_grid(DEFAULT_KD, args.scan_points[1]),
                               chain_carts=tuple(args.chain_carts), chain_kp=_grid(DEFAULT_KP, args.chain_points[0]),
                               chain_kd=_grid(DEFAULT_KD, args.chain_points[1]))
    ctx.cache['ladder_graph'] = args.ladder_graph
    try:
        path = report.write_report(args.out, ctx)
    except OSError as exc:
        raise FlexcartError(f'cannot write the report to {args.out}: {exc.strerror}') from None
    missing = ctx.cache.get('missing_sections', [])
    print(f'wrote {path}' + (f' (sections not produced for these inputs: {", ".join(missing)})' if missing else ''))
    return 0


def _grid(default: tuple, points: int) -> tuple:
    """The default grid's range with `points` points."""
    return (default[0], default[1], points)
