"""`flexcart scope`: a live page of a running graph, with its PD retunable from the page."""
from __future__ import annotations

import os

from . import common
from flexcart_core.errors import FlexcartError


def add_scope_arguments(p) -> None:
    from ..scope.server import DEFAULT_PORT, DEFAULT_WINDOW
    p.add_argument('--port', type=int, default=DEFAULT_PORT, help=f'TCP port of the page (default {DEFAULT_PORT})')
    p.add_argument('--address', default='127.0.0.1',
                   help='address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 opens it '
                        'to the network)')
    p.add_argument('--window', type=float, default=DEFAULT_WINDOW,
                   help=f'seconds of the scrolling window at start (default {DEFAULT_WINDOW:g}; '
                        'adjustable on the page)')


def register(subparsers) -> None:
    p = subparsers.add_parser(
        'scope', help='live page of a running graph: traces, stepinfo, retune Kp/Kd/setpoint',
        description='Attach to a running graph (plant + PD controller, e.g. `flexcart run`) and serve one '
                    'page on http://127.0.0.1:PORT: live cart positions with the setpoint, commanded and '
                    'motor voltage, motor current, the stepinfo of the latest step and the spec check, '
                    'notes on saturation and end stops; Kp, Kd and the setpoint are set through the '
                    "controller's parameter service. Prints the URL; runs until Ctrl-C.")
    p.add_argument('--domain-id', type=int,
                   help='ROS_DOMAIN_ID of the graph (`flexcart run` prints it; default: $ROS_DOMAIN_ID, else 0)')
    p.add_argument('--namespace', default='', help='namespace of the rig (default: none, as `flexcart run`)')
    add_scope_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..scope.server import run_scope
    domain_id = args.domain_id
    if domain_id is None:
        env = os.environ.get('ROS_DOMAIN_ID', '').strip()
        try:
            domain_id = int(env) if env else 0
        except ValueError:
            raise FlexcartError(f'ROS_DOMAIN_ID={env!r} is not an integer; give --domain-id') from None
    common.check_domain_id(domain_id)
    ns = common.check_namespace(args.namespace)
    common.check_scope_args(args.port, args.address, args.window)

    def ready(url):
        print(f'flexcart scope: attached to ROS_DOMAIN_ID {domain_id}, namespace {ns or "/"}; open {url}',
              flush=True)
    return run_scope(domain_id=domain_id, namespace=ns, port=args.port, address=args.address,
                     window=args.window, on_ready=ready)
