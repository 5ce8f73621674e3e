"""`flexcart scope` / `flexcart run --live`: bad input is one line and exit 2, before anything starts."""
import socket
import subprocess
from pathlib import Path

import pytest

FLEXCART = str(Path(__file__).resolve().parents[1] / 'tools' / 'flexcart')


def run(*args):
    return subprocess.run([FLEXCART, *args], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize('args, message', [
    (('scope', '--domain-id', '500'), '--domain-id must be in 0..232, got 500'),
    (('scope', '--window', '100'), '--window must be within [1, 60] s, got 100'),
    (('scope', '--port', '0'), '--port must be in 1..65535, got 0'),
    # Each was an "internal error" over several lines (rclpy's InvalidNamespaceException, Bokeh's
    # "Invalid host value: ::1:5006"), "port 5006 on 10.1.2.3 is in use", or a scope started on
    # domain 999 that failed with Fast DDS noise in its log.
    (('scope', '--domain-id', '150', '--namespace', 'a b'), "--namespace 'a b' is not a ROS namespace"),
    (('scope', '--domain-id', '150', '--namespace', '1abc'), "--namespace '1abc' is not a ROS namespace"),
    (('scope', '--domain-id', '150', '--address', '::1'), '--address ::1: an IPv6 address is not served'),
    (('scope', '--domain-id', '150', '--address', '192.0.2.1'), '--address: cannot listen on 192.0.2.1: Cannot assign'),
    (('run', '--kp', '40', '--kd', '1.8', '--domain-id', '999', '--live', '5153'), '--domain-id must be in 0..232, got 999'),
    (('run', '--kp', '40', '--kd', '1.8', '--live', '0'), '--live PORT must be in 1..65535, got 0'),
])
def test_scope_refuses_bad_arguments_in_one_line(args, message):
    r = run(*args)
    assert r.returncode == 2
    assert r.stderr.count('\n') == 1 and r.stderr.startswith(f'flexcart: error: {message}'), r.stderr


def test_scope_and_run_live_refuse_a_port_in_use():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        s.listen()
        port = s.getsockname()[1]
        for args, flag in ((('scope', '--port', str(port)), '--port'),
                           (('run', '--kp', '1', '--kd', '0', '--live', str(port)), '--live PORT')):   # run has no --port
            r = run(*args)
            assert r.returncode == 2
            assert r.stderr.strip() == f'flexcart: error: port {port} on 127.0.0.1 is in use (choose another with {flag})'
