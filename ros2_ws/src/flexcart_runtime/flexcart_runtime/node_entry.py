"""The node executables' entry points: SIGINT/SIGTERM are taken over before anything heavy loads.

A console script calls main() only after importing main's module; for the plant that meant
rclpy, numpy and scipy first, 0.5-0.8 s in which Python's default handler turned a Ctrl-C into
a KeyboardInterrupt traceback from inside some import (exit 1), and a SIGTERM killed the process
with no clean-up. So the entry points live here, in a module that imports only the standard
library. It installs its handlers first, then unblocks SIGINT/SIGTERM (the launcher starts the
nodes with both blocked, so that not even the interpreter's own start-up can be interrupted:
the signal waits until this module takes it), then imports the node module:
- a signal during the imports ends the process at once with exit 0: nothing exists yet that
  needs cleaning up (no context, no node, no file), and an exception raised into an import can
  come out as something else (numpy turned one into "Importing the numpy C-extensions failed");
- from the node's creation on, a signal only sets a flag (node_main.run_node ends its loop,
  destroys the node, shuts rclpy down: exit 0).
Started without the launcher (`ros2 run`, by hand), the interpreter's own start-up before the
first line of this module (~0.1 s) is Python's, as for any Python program.
"""
from __future__ import annotations

import faulthandler
import importlib
import os
import signal
import sys

STOP_SIGNALS: list[int] = []          # every SIGINT/SIGTERM received, oldest first
HANDLED = (signal.SIGINT, signal.SIGTERM)


def _exit_at_once(signum, frame):
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    os._exit(0)


def _record(signum, frame):
    STOP_SIGNALS.append(signum)


def record_signals() -> list[int]:
    """From now on a signal only sets the flag (no exception under a callback); the flag list."""
    for signum in HANDLED:
        signal.signal(signum, _record)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, HANDLED)
    return STOP_SIGNALS


def exit_now(code) -> None:
    """End the process with exit status `code` without the interpreter's finalization: tearing
    down every module of rclpy, numpy and scipy took ~0.14 s of each process's exit (measured:
    a recorder's SIGINT to its exit 0.17 s, 0.03 s without), time the launcher's shutdown waits
    for, process after process. Only once everything is closed: the node destroyed, rclpy shut
    down (its log files closed), the bag closed; stdout and stderr are flushed here."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):    # the reader went away, or the stream is closed
            pass
    os._exit(int(code or 0))


# rosidl_generator_py's package imports its Python code generator whenever it can (for build
# tools), and every message's type support goes through that package: rosidl_parser, lark and
# empy, ~60 ms of each node process's start-up (python -X importtime), code a node never runs.
CODE_GENERATOR = 'rosidl_generator_py.generate_py_impl'


def without_code_generator() -> None:
    """Mark the generator's module absent before rclpy loads: upstream's package imports it in a
    try/except ImportError (its runtime-only case), and a None in sys.modules makes that import
    raise ModuleNotFoundError at once. Type support (import_type_support) is untouched."""
    sys.modules.setdefault(CODE_GENERATOR, None)


LAUNCHER_PID = 'FLEXCART_LAUNCHER_PID'   # this process's pid, in its children's environment
PR_SET_PDEATHSIG = 1                     # linux/prctl.h


def stopping_with_this_process(env: dict) -> dict:
    """`env` for a child that is to stop when this process dies (its stop_with_launcher())."""
    return dict(env, **{LAUNCHER_PID: str(os.getpid())})


def stop_with_launcher() -> None:
    """Started by the launcher: get a SIGTERM when it dies, even by SIGKILL (Linux's parent-death
    signal), and stop as on any SIGTERM; a launcher already gone sends it at once. Without this a
    SIGKILLed `flexcart run` left its nodes running (a realtime plant driving the motor to the end
    of its duration, a controller and a recorder waiting for ever) with nobody to stop them."""
    launcher = os.environ.get(LAUNCHER_PID)
    if not launcher or not sys.platform.startswith('linux'):
        return
    import ctypes
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != launcher:
        os.kill(os.getpid(), signal.SIGTERM)


def run(module: str, args=None) -> int:
    """Import `module` under the start-up handler, run its main(args), and end the process with
    its exit status (exit_now)."""
    faulthandler.enable()        # a crash in the middleware leaves the Python stack in the log
    for signum in HANDLED:
        signal.signal(signum, _exit_at_once)
    stop_with_launcher()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, HANDLED)   # a signal held by the launcher lands here
    without_code_generator()
    node_module = importlib.import_module(module)
    record_signals()
    exit_now(node_module.main(args))
