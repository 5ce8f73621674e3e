"""`flexcart run`: the plant, the PD controller and a recorder as separate processes."""
from __future__ import annotations

from . import common
from flexcart_core.errors import FlexcartError


def register(subparsers) -> None:
    p = subparsers.add_parser('run', help='run the node graph (plant, PD controller, recorder)',
                              description='Start the plant node, the PD controller node and a bag recorder '
                                          'as separate processes on an isolated ROS domain, wait for the run '
                                          'and stop them cleanly.')
    common.add_controller_args(p)
    common.add_reference_args(p, setpoint_default=0.01)
    p.add_argument('--duration', type=float, default=10.0, help='simulated seconds (default 10)')
    p.add_argument('--mode', choices=['lockstep', 'realtime'], default='lockstep')
    common.add_rate_args(p)
    p.add_argument('--bag', metavar='DIR', help='record a rosbag2 bag into DIR (must not exist)')
    p.add_argument('--storage', choices=['mcap', 'sqlite3'], default='mcap',
                   help='rosbag2 storage of the bag (default mcap: opens in Foxglove/Lichtblick)')
    p.add_argument('--domain-id', type=int, help='ROS_DOMAIN_ID (default: a random free-ish one, printed)')
    common.add_params_args(p)
    p.add_argument('--plant-arg', action='append', default=[], metavar='NAME:=VALUE',
                   help='extra plant node parameter, e.g. encoder_noise:=0.5 (repeatable)')
    p.add_argument('--controller-arg', action='append', default=[], metavar='NAME:=VALUE',
                   help='extra controller node parameter (repeatable)')
    p.add_argument('--composed', action='store_true',
                   help='lockstep only: plant, controller and recorder as nodes of one process and one '
                        'executor (still talking over their topics; the same bag, faster)')
    p.add_argument('--pin-cpus', action='store_true',
                   help='separate processes only: the plant on a CPU of its own, the controller and the '
                        'recorder on the others (faster on a quiet machine, much slower beside busy ones)')
    p.add_argument('--json', action='store_true', help='print the run result as JSON')
    p.add_argument('--live', nargs='?', type=int, const=5006, metavar='PORT',
                   help='also serve the live scope page (`flexcart scope`) on http://127.0.0.1:PORT '
                        '(default 5006) for the length of the run; best with --mode realtime')
    p.set_defaults(func=run)


def run(args) -> int:
    from ..graph.launcher import run_graph
    common.check_controller_args(args)
    common.check_reference_args(args, step=False)
    common.check_carts(args)
    common.check_rates(args)
    common.check_run_length(args)
    if args.composed:
        from ..graph.composed import check_composed
        check_composed(args.mode, 'events', None, None, args.pin_cpus)
    _check_domain_free(args.domain_id)
    live = _start_live(args) if args.live is not None else None
    try:
        result = _run(args, run_graph, live)
    finally:
        if live is not None:
            live.stop()
    return _report(args, result)


def _check_domain_free(domain_id) -> None:
    """An explicit --domain-id that a DDS participant holds already is refused: two runs there
    drove each other's plants and recorded each other's samples, both exit 0. (A run picks a free
    domain itself when none is given; run_graph, called from Python, lets a test share one.)"""
    from ..graph.launcher import domain_in_use
    common.check_domain_id(domain_id)      # before --live's scope starts
    if domain_id is not None and domain_in_use(domain_id):
        raise FlexcartError(f'--domain-id {domain_id} is in use on this machine (another graph, or a node '
                            'started there): a run there would mix its messages with theirs; choose '
                            'another, or leave --domain-id out to get a free one')


def _start_live(args):
    """The scope beside the run: on the run's domain, up (and subscribed) before the plant starts."""
    import sys
    import tempfile
    from pathlib import Path
    from ..graph.launcher import pick_domain_id
    from ..scope.server import LiveScope
    common.check_scope_args(args.live, '127.0.0.1', 10.0, port_flag='--live PORT')
    if args.domain_id is None:
        args.domain_id = pick_domain_id()
    log = Path(tempfile.mkdtemp(prefix='flexcart-scope-')) / 'scope.log'
    live = LiveScope(domain_id=args.domain_id, port=args.live, log_path=log)
    url = live.start()
    print(f'flexcart run: live scope on {url} (log {log})', file=sys.stderr, flush=True)
    return live


def _run(args, run_graph, live):
    return run_graph(args.kp, args.kd, args.setpoint, args.duration, mode=args.mode, bag=args.bag,
                       domain_id=args.domain_id, params_file=args.params, n_carts=args.carts, tau=args.tau,
                       pd_form=args.pd_form, derivative_on=args.derivative_on, plant_rate=args.plant_rate,
                       controller_rate=args.controller_rate, plant_args=args.plant_arg,
                       controller_args=args.controller_arg, progress=not args.json, storage=args.storage,
                       extra_readers=1 if live is not None else 0, composed=args.composed,
                       pin_cpus=args.pin_cpus)


def _report(args, result) -> int:
    if args.json:
        common.print_json({'ok': result.ok, 'failed': result.failed, 'message': result.message,
                    'bag': str(result.bag_path) if result.bag_path else None, 'returncodes': result.returncodes,
                    'domain_id': result.domain_id, 'mode': result.mode, 'sim_time': result.sim_time,
                    'wall_time': result.wall_time, 'log_dir': str(result.log_dir)})
    if not result.ok:
        raise FlexcartError(f'{result.failed} failed: {result.message} (logs in {result.log_dir})')
    if not args.json:
        speed = result.sim_time / result.wall_time if result.wall_time > 0 else float('nan')
        print(f'run done: {result.sim_time:.3f} s simulated in {result.wall_time:.2f} s wall '
              f'({speed:.1f}x), domain {result.domain_id}'
              + (f', bag {result.bag_path}' if result.bag_path else ''))
        if result.bag_path:
            print(f'analyze with: flexcart analyze {result.bag_path}')
    return 0
