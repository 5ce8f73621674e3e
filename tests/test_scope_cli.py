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
])
def test_scope_refuses_bad_arguments_in_one_line(args, message):
    r = run(*args)
    assert r.returncode == 2
    assert r.stderr.strip() == f'flexcart: error: {message}'


def test_scope_and_run_live_refuse_a_port_in_use():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        s.listen()
        port = s.getsockname()[1]
        for args in (('scope', '--port', str(port)), ('run', '--kp', '1', '--kd', '0', '--live', str(port))):
            r = run(*args)
            assert r.returncode == 2
            assert r.stderr.strip() == f'flexcart: error: port {port} on 127.0.0.1 is in use (choose another with --port)'
