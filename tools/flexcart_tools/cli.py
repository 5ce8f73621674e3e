"""`flexcart`: the command-line front of the design workbench, the launcher and the analysis.

Each subcommand lives in a module `cmd_<name>.py` with `register(subparsers)`; this file only
dispatches and turns errors into one line on stderr with a non-zero exit (`--debug` shows the
traceback).
"""
from __future__ import annotations

import argparse
import importlib
import sys

from . import rosenv
from .errors import FlexcartError

# (module, ...) in the order `flexcart --help` lists them. A module that is not there yet is
# simply not offered.
COMMAND_MODULES = (
    'cmd_env', 'cmd_model', 'cmd_closed_loop', 'cmd_scan', 'cmd_simulate', 'cmd_report',
    'cmd_run', 'cmd_analyze', 'cmd_demo', 'cmd_design', 'cmd_robust', 'cmd_ladder',
    'cmd_scope',
    'cmd_bag',
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='flexcart',
        description='Digital twin and design workbench of the Quanser IP02 + Linear Flexible Joint rig.')
    parser.add_argument('--debug', action='store_true', help='show tracebacks of errors')
    parser.add_argument('--discovery-range', choices=['LOCALHOST', 'SUBNET', 'SYSTEM_DEFAULT', 'OFF'],
                        help='ROS_AUTOMATIC_DISCOVERY_RANGE for the nodes started (default LOCALHOST)')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f'.{name}', __package__)
        except ModuleNotFoundError as exc:
            if exc.name == f'{__package__}.{name}':
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    raw = sys.argv[1:] if argv is None else argv
    if argv is None:
        # FLEXCART_DISCOVERY_RANGE carries an explicit --discovery-range into the re-exec.
        if '--discovery-range' in raw:
            i = raw.index('--discovery-range')
            if i + 1 < len(raw):
                import os
                os.environ['FLEXCART_DISCOVERY_RANGE'] = raw[i + 1]
        rosenv.ensure_environment()
    debug = '--debug' in raw
    try:
        parser = build_parser()
        args = parser.parse_args(raw)
        if not getattr(args, 'func', None):
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except FlexcartError as exc:
        if debug:
            raise
        print(f'flexcart: error: {exc}', file=sys.stderr)
        return exc.exit_code
    except BrokenPipeError:
        # The reader went away (`flexcart model | head`): not an error of ours.
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print('flexcart: interrupted', file=sys.stderr)
        return 130
    except Exception as exc:  # a one-line report instead of a traceback, as promised
        if debug:
            raise
        from flexcart_plant.params import ParamsError
        if isinstance(exc, ParamsError):
            print(f'flexcart: error: {exc}', file=sys.stderr)
            return 2
        print(f'flexcart: internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)',
              file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
