"""`flexcart`: the command-line front of the design workbench, the launcher and the analysis.

Each subcommand lives in a module `commands/<name>.py` with `register(subparsers)`; this file only
dispatches and turns errors into one line on stderr with a non-zero exit (`--debug` shows the
traceback).
"""
from __future__ import annotations

import argparse
import re
import importlib
import signal
import sys
import warnings

from .graph import rosenv
from .graph.processes import hold_stop

# The command modules (flexcart_tools.commands.<name>) in the order `flexcart --help` lists them.
COMMAND_MODULES = (
    'env', 'model', 'closed_loop', 'scan', 'simulate', 'report', 'run', 'analyze', 'demo', 'design',
    'robust', 'ladder', 'scope', 'bag',
)


# A supervisor's stop (SIGTERM: `timeout`, systemd, `docker stop`) and a closed terminal (SIGHUP)
# end a command as Ctrl-C does, so its clean-up runs: run_graph stops the nodes in order and the
# recorder closes the bag. Python's default for both ends the process at once, which left a run's
# plant, controller and recorder running with nobody to stop them. Any of the three that comes
# while the launcher stops its processes waits until they are stopped (processes.stops_held).
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


class Stopped(KeyboardInterrupt):
    """A command ended by SIGTERM or SIGHUP (handled as a Ctrl-C, exit 128 + the signal)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _stop_as_ctrl_c(signum, frame):
    if hold_stop(signum):
        return
    # Once: a second stop must not cut the clean-up short (its own waits are bounded:
    # graph.processes.STOP_TIMEOUTS, then SIGKILL).
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    raise Stopped(signum)


def _interrupt(signum, frame):
    if not hold_stop(signum):
        raise KeyboardInterrupt


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='flexcart',
        description='Digital twin and design workbench of the Quanser IP02 + Linear Flexible Joint rig.')
    parser.add_argument('--debug', action='store_true', help='show tracebacks of errors')
    parser.add_argument('--discovery-range', choices=rosenv.DISCOVERY_RANGES,
                        help='ROS_AUTOMATIC_DISCOVERY_RANGE for the nodes started (default LOCALHOST)')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    for name in COMMAND_MODULES:
        importlib.import_module(f'{__package__}.commands.{name}').register(sub)
    _negative_numbers_are_values(parser)
    return parser


# argparse takes -1e-3 or -inf for an option (its pattern knows -1 and -1.5 only): `--kd -1e-3`
# failed with "expected one argument". No option of ours looks like a number.
_NEGATIVE_NUMBER = re.compile(r'^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$', re.IGNORECASE)


def _negative_numbers_are_values(parser) -> None:
    parser._negative_number_matcher = _NEGATIVE_NUMBER
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _negative_numbers_are_values(child)


def main(argv: list[str] | None = None) -> int:
    raw = sys.argv[1:] if argv is None else argv
    if argv is None:
        # FLEXCART_DISCOVERY_RANGE carries an explicit --discovery-range into the re-exec.
        if '--discovery-range' in raw:
            i = raw.index('--discovery-range')
            if i + 1 < len(raw):
                import os
                os.environ['FLEXCART_DISCOVERY_RANGE'] = raw[i + 1]
        bad_range = rosenv.bad_discovery_range()
        if bad_range:
            print(f'flexcart: error: {bad_range}', file=sys.stderr)
            return 2
        rosenv.ensure_environment()
        for s, handler in ((signal.SIGTERM, _stop_as_ctrl_c), (signal.SIGHUP, _stop_as_ctrl_c),
                           (signal.SIGINT, _interrupt)):
            if signal.getsignal(s) is not signal.SIG_IGN:    # ignored by whoever started us: kept so
                signal.signal(s, handler)
    # numpy's floating-point warnings ("overflow encountered in divide") are not for a user: a
    # figure that overflowed is reported as n/a or refused in one line.
    warnings.filterwarnings('ignore', category=RuntimeWarning, module='numpy')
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
    except Stopped as exc:
        print(f'flexcart: stopped by {signal.Signals(exc.signum).name}', file=sys.stderr)
        return 128 + exc.signum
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
