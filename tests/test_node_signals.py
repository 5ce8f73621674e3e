"""A Ctrl-C (SIGINT) or a SIGTERM at any moment of a node's start-up ends it with exit 0 and no
traceback (issue 17: a SIGINT 0.2-0.5 s after the start landed inside `import scipy.special` and
printed a KeyboardInterrupt traceback; a SIGTERM then killed the node with no clean-up).

Two ways a node is started:
- by the launcher (`flexcart run`), which holds SIGINT/SIGTERM blocked until the node has its
  handlers (launcher.popen_holding_stop_signals): every moment from the Popen on is covered;
- by hand or `ros2 run` (nothing held): every moment from the node's own first line on is
  covered; before it, the interpreter's start-up is Python's. The test waits until the final
  interpreter runs (after the ROS wheels' bootstrap re-exec: its environ has the guard, and it
  has installed Python's SIGINT handler), then signals well inside the node's imports.
"""
import os
import signal
import subprocess
import time

import pytest

from flexcart_tools.launcher import CONTROLLER_EXE, PLANT_EXE, pick_domain_id, popen_holding_stop_signals

DOMAIN = str(pick_domain_id())
NODES = {'plant': PLANT_EXE, 'controller': CONTROLLER_EXE}
ARGS = ['--ros-args', '-p', 'mode:=realtime', '-p', 'wait_subscribers:=1']
GUARD = b'_ROS_WHEELS_BOOTSTRAP_COMPLETE=1'


def _env():
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    env['ROS_DOMAIN_ID'] = DOMAIN
    return env


def _finish(proc, what):
    try:
        out = proc.communicate(timeout=20)[0]
    except subprocess.TimeoutExpired:
        proc.kill()
        out = proc.communicate()[0]
    assert proc.returncode == 0 and 'Traceback' not in out, f'{what}: exit {proc.returncode}\n{out[-2000:]}'


@pytest.mark.parametrize('name', sorted(NODES))
@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_a_node_started_by_the_launcher_stops_cleanly_on_a_signal_at_any_moment(name, signum):
    # From the Popen on: the interpreter's start, the imports, node creation, discovery, running.
    for delay in (0.0, 0.02, 0.05, 0.1, 0.2, 0.35, 0.6, 1.0):
        proc = popen_holding_stop_signals([str(NODES[name])] + ARGS, env=_env(), stdout=subprocess.PIPE,
                                          stderr=subprocess.STDOUT, text=True)
        time.sleep(delay)
        proc.send_signal(signum)
        _finish(proc, f'{name}, {signum.name} {delay} s after the start')


def _final_interpreter_running(pid) -> bool:
    """The process is the interpreter after the bootstrap re-exec, with Python's SIGINT handler in."""
    try:
        with open(f'/proc/{pid}/environ', 'rb') as f:
            if GUARD not in f.read().split(b'\0'):
                return False
        with open(f'/proc/{pid}/status') as f:
            caught = next(int(line.split()[1], 16) for line in f if line.startswith('SigCgt:'))
    except (OSError, StopIteration):
        return False
    return bool(caught & (1 << (signal.SIGINT - 1)))


@pytest.mark.parametrize('name', sorted(NODES))
def test_a_node_started_by_hand_stops_cleanly_on_ctrl_c_during_its_imports(name):
    # 0.2-0.4 s after the interpreter is up the node is importing rclpy/numpy/scipy (0.3-0.8 s);
    # on the earlier code that gave a KeyboardInterrupt traceback and exit 1.
    for delay in (0.2, 0.3, 0.4):
        proc = subprocess.Popen([str(NODES[name])] + ARGS, env=_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        t0 = time.monotonic()
        while not _final_interpreter_running(proc.pid):
            assert proc.poll() is None and time.monotonic() - t0 < 30, 'the node never started'
            time.sleep(0.001)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _finish(proc, f'{name}, SIGINT {delay} s into its start-up')
