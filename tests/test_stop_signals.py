"""`flexcart run` stopped by a supervisor (SIGTERM: `timeout`, systemd, `docker stop`; SIGHUP: its
terminal closed) ends as Ctrl-C ends it: the nodes stopped in order, the bag closed complete, one
line and exit 128 + the signal, and no process of the run left behind. (Python's default for
both signals ended the launcher at once and left the plant, the controller and the recorder
running with nobody to stop them.)
"""
import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from flexcart_tools.bags import load_run

from test_composed import _encoder_count

ROOT = Path(__file__).resolve().parents[1]


def _env():
    return {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}


def _processes_with_files_in(directory: Path) -> list[int]:
    """Pids of the processes that hold a file open in `directory` (a run's node logs)."""
    pids = []
    for fd_dir in Path('/proc').glob('[0-9]*/fd'):
        try:
            if any(os.readlink(fd).startswith(str(directory) + '/') for fd in fd_dir.iterdir()):
                pids.append(int(fd_dir.parent.name))
        except OSError:              # gone meanwhile, or not ours to read
            continue
    return pids


@pytest.mark.parametrize('signum', [signal.SIGTERM, signal.SIGHUP], ids=['SIGTERM', 'SIGHUP'])
def test_run_stopped_by_sigterm_or_sighup_stops_its_nodes_and_closes_the_bag(tmp_path, signum):
    bag = tmp_path / 'stopped'
    duration = 300.0                 # far beyond the moment of the signal at any speed
    proc = subprocess.Popen([str(ROOT / 'tools' / 'flexcart'), 'run', '--kp', '20', '--kd', '1', '--setpoint', '0.01',
                             '--duration', str(duration), '--bag', str(bag)],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log_dir = None
    try:
        t0 = time.monotonic()
        while _encoder_count(bag) < 1000 and proc.poll() is None and time.monotonic() - t0 < 120:
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=60)
        found = re.search(r'logs in (\S+)', err)
        log_dir = Path(found.group(1)) if found else None
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert log_dir is not None and log_dir.is_dir(), err
    left = _processes_with_files_in(log_dir)
    for pid in left:                 # not to leave them running after a failed test
        os.kill(pid, signal.SIGKILL)
    assert left == [], f'processes of the run still running after the launcher ended: {left}'
    name = signal.Signals(signum).name
    assert proc.returncode == 128 + signum, err
    assert 'Traceback' not in err and err.strip().splitlines()[-1] == f'flexcart: stopped by {name}', err
    data = load_run(bag)
    assert data.complete, data.meta
    assert data.encoder['sample'].size >= 1000


def test_a_stop_during_the_ordered_stop_waits_for_its_end_then_comes_again():
    from flexcart_tools.graph.processes import hold_stop, stops_held
    seen = []

    def handler(signum, frame):
        seen.append(('held' if hold_stop(signum) else 'delivered', signum))
    old = signal.signal(signal.SIGUSR1, handler)
    try:
        with stops_held():
            os.kill(os.getpid(), signal.SIGUSR1)
            time.sleep(0.01)                       # the handler runs in this (the main) thread
            assert seen == [('held', signal.SIGUSR1)]
        assert seen == [('held', signal.SIGUSR1), ('delivered', signal.SIGUSR1)]
        os.kill(os.getpid(), signal.SIGUSR1)       # outside the block: at once
        time.sleep(0.01)
        assert seen[-1] == ('delivered', signal.SIGUSR1) and len(seen) == 3
    finally:
        signal.signal(signal.SIGUSR1, old)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


@pytest.mark.parametrize('live', [False, True], ids=['run', 'run --live'])
def test_run_whose_launcher_is_sigkilled_stops_its_nodes_and_closes_the_bag(tmp_path, live):
    """SIGKILL cannot be handled: the nodes (and the live scope's server) get SIGTERM from the
    kernel when the launcher dies (Linux's parent-death signal) and stop as on any SIGTERM."""
    bag = tmp_path / 'orphaned'
    argv = [str(ROOT / 'tools' / 'flexcart'), 'run', '--kp', '20', '--kd', '1', '--setpoint', '0.01',
            '--duration', '300', '--bag', str(bag)] + (['--live', str(_free_port())] if live else [])
    proc = subprocess.Popen(argv, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while _encoder_count(bag) < 1000 and proc.poll() is None and time.monotonic() - t0 < 120:
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()
        proc.kill()
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    dirs = [Path(re.search(r'logs in (\S+)', err).group(1))]
    if live:
        dirs.append(Path(re.search(r'live scope on \S+ \(log (\S+)\)', err).group(1)).parent)
    t0 = time.monotonic()
    while (left := [p for d in dirs for p in _processes_with_files_in(d)]) and time.monotonic() - t0 < 30:
        time.sleep(0.1)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert left == [], f'processes of the run still running 30 s after the launcher was killed: {left}'
    data = load_run(bag)
    assert data.complete, data.meta
    assert data.encoder['sample'].size >= 1000
