"""`flexcart`: the command-line front of the design workbench, the launcher and the analysis.

Each subcommand lives in a module `commands/<name>.py` with `register(subparsers)`; this file only
dispatches and turns errors into one line on stderr with a non-zero exit (`--debug` shows the
traceback).
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .graph import rosenv

# The command modules (flexcart_tools.commands.<name>) in the order `flexcart --help` lists them.
COMMAND_MODULES = (
    'env', 'model', 'closed_loop', 'scan', 'simulate', 'report', 'run', 'analyze', 'demo', 'design',
    'robust', 'ladder', 'scope', 'bag',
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
        importlib.import_module(f'{__package__}.commands.{name}').register(sub)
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
    # Only now is the workspace (flexcart_core among it) on the path.
    from flexcart_core.errors import FlexcartError
    from flexcart_core.params import ParamsError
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
        if isinstance(exc, ParamsError):
            print(f'flexcart: error: {exc}', file=sys.stderr)
            return 2
        print(f'flexcart: internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)',
              file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
