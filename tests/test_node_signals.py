"""A Ctrl-C (SIGINT) or a SIGTERM at any moment of a node's start-up ends it with exit 0 and no
traceback (issue 17: a SIGINT 0.2-0.5 s after the start landed inside `import scipy.special` and
printed a KeyboardInterrupt traceback; a SIGTERM then killed the node with no clean-up).

Two ways a node is started:
- by the launcher (`flexcart run`), which holds SIGINT/SIGTERM blocked until the node has its
  handlers (processes.popen_holding_stop_signals): every moment from the Popen on is covered;
- by hand or `ros2 run` (nothing held): every moment from the node's own first line on is
  covered (the test waits for node_entry's handlers, then signals during the imports); before
  it, the interpreter's start-up is Python's.
"""
import os
import signal
import subprocess
import sys
import time

import pytest

from flexcart_tools.graph.launcher import CONTROLLER_EXE, PLANT_EXE, pick_domain_id
from flexcart_tools.graph.processes import popen_holding_stop_signals

DOMAIN = str(pick_domain_id())
NODES = {'plant': PLANT_EXE, 'controller': CONTROLLER_EXE}
ARGS = ['--ros-args', '-p', 'mode:=realtime', '-p', 'wait_subscribers:=1']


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


def _node_handler_installed(pid) -> bool:
    """node_entry's handlers are in: SIGTERM is caught (Python itself never catches SIGTERM)."""
    try:
        with open(f'/proc/{pid}/status') as f:
            caught = next(int(line.split()[1], 16) for line in f if line.startswith('SigCgt:'))
    except (OSError, StopIteration):
        return False
    return bool(caught & (1 << (signal.SIGTERM - 1)))


@pytest.mark.parametrize('name', sorted(NODES))
def test_a_node_started_by_hand_stops_cleanly_on_ctrl_c_from_its_first_line_on(name):
    # From node_entry's first line on: during the imports that follow at once (rclpy, numpy,
    # scipy: 0.3-0.8 s), node creation, discovery. (Earlier, Python's own handler was in charge
    # until run_node, after the imports: a KeyboardInterrupt traceback and exit 1; the launcher
    # test above fails on that code. Before node_entry's first line the interpreter is starting,
    # which no program can take over; waiting for the handler keeps this test off that window
    # on a loaded machine, where it lasted longer than 0.2 s.)
    for delay in (0.0, 0.05, 0.15, 0.3):
        proc = subprocess.Popen([str(NODES[name])] + ARGS, env=_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        t0 = time.monotonic()
        while not _node_handler_installed(proc.pid):
            assert proc.poll() is None and time.monotonic() - t0 < 30, 'the node never started'
            time.sleep(0.001)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _finish(proc, f'{name}, SIGINT {delay} s after its handlers were in')


HUNG_CHILD = '''
import signal, sys, time
signal.signal(signal.SIGINT, signal.SIG_IGN)     # a node hung in its teardown: stops are not heard
signal.signal(signal.SIGTERM, signal.SIG_IGN)
def stuck_in_teardown():
    print('up', flush=True)
    while True:
        time.sleep(0.05)
stuck_in_teardown()
'''


def _hung_child(name, tmp_path, monkeypatch):
    """HUNG_CHILD as node `name`, up; stops escalate after 0.3 s each."""
    from flexcart_tools.graph import processes
    monkeypatch.setattr(processes, 'STOP_TIMEOUTS', (0.3, 0.3))
    child = processes.NodeProcess(name, [sys.executable, '-X', 'faulthandler', '-c', HUNG_CHILD],
                                  env=dict(os.environ), log_dir=tmp_path)
    t0 = time.monotonic()
    while 'up' not in (tmp_path / f'{name}.log').read_text():
        assert time.monotonic() - t0 < 30, 'the child never started'
        time.sleep(0.01)
    return child


def test_a_child_that_ignores_sigint_and_sigterm_leaves_its_stacks_in_its_log(tmp_path, monkeypatch):
    """processes.NodeProcess.stop(): SIGINT, SIGTERM, then SIGABRT, which faulthandler (on in every
    child) answers with each thread's Python stack in the child's log, then SIGKILL if needed.
    (A stop that went straight to SIGKILL left nothing to say where a node hung; fresh-clone
    `make test` s9a: "controller: killed by SIGKILL" after 8 s, its log silent.)"""
    child = _hung_child('hung', tmp_path, monkeypatch)
    code = child.stop()
    log = (tmp_path / 'hung.log').read_text()
    assert code == -signal.SIGABRT, log
    assert 'Fatal Python error: Aborted' in log and 'in stuck_in_teardown' in log, log
    said = child.how_it_ended(code)
    assert 'did not stop on SIGINT or SIGTERM' in said and str(tmp_path / 'hung.log') in said, said


def test_a_node_that_hangs_at_the_end_of_a_run_is_reported_hung_by_the_run(tmp_path, monkeypatch):
    """The run's own message for a controller or recorder that had to be aborted at its stop: it
    said "controller failed: killed by SIGKILL" for a controller stopped with SIGSTOP mid-run,
    not that it hung and where its stacks are."""
    from flexcart_tools.graph import launcher
    child = _hung_child('controller', tmp_path, monkeypatch)
    run = launcher._GraphRun('lockstep', 1.0, 0, tmp_path, None, '', {}, False, 60.0, time.monotonic())
    run.procs['controller'] = child
    run.codes['controller'] = child.stop()
    result = run._result(time.monotonic())
    assert result.failed == 'controller'
    assert 'did not stop on SIGINT or SIGTERM (hung)' in result.message and 'controller.log' in result.message, result.message
