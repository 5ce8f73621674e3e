"""`flexcart report`: write the self-contained HTML design report (Part 1, Part 2 and Q5)."""
from __future__ import annotations

import math

from flexcart_core.errors import FlexcartError
from flexcart_core.pd import PD_FORMS


def register(sub) -> None:
    p = sub.add_parser('report', help='write the HTML design report (Part 1, Part 2 and Q5 answered with figures)',
                       description='Write one self-contained HTML page (figures embedded) answering the '
                                   'questions of Part 1 (open loop), Part 2 (PD closed loop) and Q5 (longer chains) from the current '
                                   'parameters.')
    p.add_argument('--out', metavar='DIR', default='report', help='output folder (default: ./report)')
    p.add_argument('--params', metavar='FILE', help='rig parameters YAML (default: the shipped rig.yaml)')
    p.add_argument('--carts', type=int, metavar='N', help='number of carts (default: as in the parameters file)')
    p.add_argument('--kp', type=float, help='proportional gain Kp (V/m) of the design shown; with --kd')
    p.add_argument('--kd', type=float, help='derivative gain Kd (V*s/m) of the design shown; with --kp')
    p.add_argument('--tau', type=float, default=0.005, help='derivative filter time constant (s, default 0.005)')
    p.add_argument('--form', choices=PD_FORMS, default='filtered-derivative',
                   help='PD form (default filtered-derivative: Kp + Kd s/(tau s + 1))')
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
    from flexcart_core.params import ParamsError, load_params
    from .. import report
    if (args.kp is None) != (args.kd is None):
        raise FlexcartError('--kp and --kd go together')
    for name in ('kp', 'kd', 'tau', 'step'):
        v = getattr(args, name)
        if v is not None and not math.isfinite(v):
            raise FlexcartError(f'--{name} must be a finite number, got {v}')
    if args.tau <= 0:
        raise FlexcartError(f'--tau must be > 0 s, got {args.tau}')
    if args.carts is not None and args.carts < 1:
        raise FlexcartError(f'--carts must be >= 1, got {args.carts}')
    try:
        params = load_params(args.params, n_carts=args.carts)
    except ParamsError as exc:
        raise FlexcartError(str(exc)) from None
    if not 0 < abs(args.step) < params.travel / 2:
        raise FlexcartError(f'--step must be non-zero and within the half travel {params.travel / 2} m, got {args.step}')
    if min(args.scan_points) < 2:
        raise FlexcartError(f'--scan-points needs at least 2 points per axis, got {args.scan_points}')
    if min(args.chain_points) < 2:
        raise FlexcartError(f'--chain-points needs at least 2 points per axis, got {list(args.chain_points)}')
    if args.plant == 'seed' and params.n_carts != 2:
        raise FlexcartError("--plant seed is the seed's 2-cart G1; it cannot be combined with --carts other than 2")
    if min(args.chain_carts) < 1:
        raise FlexcartError(f'--chain-carts must all be >= 1, got {list(args.chain_carts)}')
    ctx = report.ReportContext(params, kp=args.kp, kd=args.kd, tau=args.tau, form=args.form, step_size=args.step,
                               plant=args.plant,
                               scan_kp=(-200.0, 200.0, args.scan_points[0]), scan_kd=(-10.0, 10.0, args.scan_points[1]),
                               chain_carts=tuple(args.chain_carts), chain_kp=(-200.0, 200.0, args.chain_points[0]),
                               chain_kd=(-10.0, 10.0, args.chain_points[1]))
    ctx.cache['ladder_graph'] = args.ladder_graph
    try:
        path = report.write_report(args.out, ctx)
    except OSError as exc:
        raise FlexcartError(f'cannot write the report to {args.out}: {exc.strerror}') from None
    missing = ctx.cache.get('missing_sections', [])
    print(f'wrote {path}' + (f' (sections not produced for these inputs: {", ".join(missing)})' if missing else ''))
    return 0
