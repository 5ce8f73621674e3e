"""Bad input to the analysis commands: one line `flexcart: error: ...`, exit 2, never a traceback,
an 'internal error', a hang or a figure that is not true. Each case here once did one of those."""
import json
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def flexcart(*args, timeout=120):
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    env['MPLBACKEND'] = 'Agg'
    return subprocess.run([str(ROOT / 'tools' / 'flexcart'), *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.mark.parametrize('args, words', [
    (['closed-loop', '--kp', '40', '--kd', '1.8', '--tau', '1e-10'], '--tau'),        # said "stable: no"
    (['robust', '--kp', '40', '--kd', '1.8', '--tau', '1e-9', '--samples', '5'], '--tau'),   # All-NaN slice
    (['model', '--carts', '18'], '--carts'),                                         # brentq ValueError
    (['closed-loop', '--kp', '40', '--kd', '1.8', '--carts', '1000000'], '--carts'),   # ran on, minutes
    (['scan', '--kp', '1', '100', 'inf', '--kd', '0', '5', '5', '--no-figures'], '--kp'),   # OverflowError
    (['scan', '--kp', '1', '100', '1e30', '--kd', '0', '5', '5', '--no-figures'], 'larger than'),
    (['design', '--kp', '0', '200', '100000', '--kd', '-10', '10', '100000', '--samples', '2'], 'larger than'),
    (['report', '--ladder-graph', 'none', '--scan-points', '100000', '100000'], 'larger than'),   # 74.5 GiB
    (['simulate', '--kp', '40', '--kd', '1.8', '--duration', '0.0005'], '--duration'),  # t and y same length
    (['ladder', '--kp', '40', '--kd', '1.8', '--graph', 'none', '--duration', '0.0005'], '--duration'),
    (['simulate', '--kp', '40', '--kd', '1.8', '--fidelity', 'rig', '--seed', '-1'], '--seed'),
    (['robust', '--kp', '40', '--kd', '1.8', '--samples', '5', '--seed', '-1'], '--seed'),
    (['simulate', '--kp', '40', '--kd', '1.8', '--out', '/sys/kernel'], '--out'),      # PermissionError
    # numpy's RuntimeWarning lines came first, then numpy's "Array must not contain infs or NaNs"
    (['closed-loop', '--kp', '1e300', '--kd', '1.8'], 'too large: the closed loop\'s coefficients overflow'),
    (['closed-loop', '--kp', '1', '--kd', '1e300'], 'too large: the closed loop\'s coefficients overflow'),
    # The rungs without a supply limit overflowed (OverflowError in the D/A's round); the page's
    # step figure hit a singular matrix at Kp 1e4: internal errors, exit 1.
    (['ladder', '--kp', '1e9', '--kd', '1e9', '--graph', 'none'], "--kp must be within [-1000, 1000] (the PD node's range)"),
    (['report', '--kp', '40', '--kd', '1e4', '--out', '/tmp/never-written'], "--kd must be within [-100, 100]"),
    # 0.1 ms rounded to 0 plant samples, which the plant takes for "run forever" (sim 124 s of 0.0001).
    (['run', '--kp', '40', '--kd', '1.8', '--duration', '0.0001'], '--duration must be at least one controller period'),
    # OFF: no node finds another, the run hung 120 s and blamed the plant; 'subnet': rcl's fallback.
    (['--discovery-range', 'OFF', 'run', '--kp', '40', '--kd', '1.8', '--duration', '1'], "discovery range 'OFF'"),
    # distributed's Client raised, then its half-built object's __del__ printed a traceback after
    # a 20 s wait; '' ran serially, also beside --workers.
    (['scan', '--kp', '-50', '50', '5', '--kd', '-5', '5', '5', '--no-figures', '--out', '/tmp/never-written',
      '--scheduler', 'garbage://x'], "--scheduler 'garbage://x' is not a scheduler address"),
    (['robust', '--kp', '40', '--kd', '1.8', '--samples', '5', '--scheduler', 'tcp://127.0.0.1:abc'], 'not a scheduler address'),
    (['robust', '--kp', '40', '--kd', '1.8', '--samples', '5', '--scheduler', ''], "--scheduler '' is not a scheduler address"),
    (['robust', '--kp', '40', '--kd', '1.8', '--samples', '5', '--scheduler', '', '--workers', '2'], 'exclude each other'),
    # The recorder failed with a PermissionError traceback in its log, after every node had started.
    (['run', '--kp', '40', '--kd', '1.8', '--duration', '0.2', '--bag', '/sys/flexcart-bag', '--json'],
     'cannot create the bag in /sys'),
    (['run', '--kp', '40', '--kd', '1.8', '--plant-arg', 'use_sim_time:=true', '--duration', '0.5', '--json'],
     'use_sim_time: must be false'),
    (['design', '--kp', '30', '50', '3', '--kd', '1', '2', '3', '--samples', '2', '--out', '/sys/kernel'], '--out'),
])
def test_bad_input_is_one_line_and_exit_2(args, words):
    proc = flexcart(*args)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith('flexcart: error: ') and words in lines[0], proc.stderr[-2000:]


def test_negative_numbers_in_exponent_notation_are_values_not_options():
    # argparse took `--kd -1e-3` for an option ("expected one argument"); `--kd=-1e-3` worked.
    a = flexcart('closed-loop', '--kp', '40', '--kd', '-1e-3', '--json')
    b = flexcart('closed-loop', '--kp', '40', '--kd=-0.001', '--json')
    assert a.returncode == b.returncode == 0, a.stderr
    assert json.loads(a.stdout) == json.loads(b.stdout)


def test_an_unstable_simulation_is_not_within_the_supply_or_the_current_limit():
    # The state overflowed to inf/NaN; NaN > 5 V is False, so it printed "within the supply".
    proc = flexcart('simulate', '--kp', '1e6', '--kd', '1.8', '--json')
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out['saturated'] is not False and out['over_current'] is not False, out
    text = flexcart('simulate', '--kp', '1e6', '--kd', '1.8').stdout
    assert 'within the supply' not in text and 'within the 1 A' not in text, text


def test_the_cli_of_a_checkout_never_set_up_says_so_instead_of_re_executing_for_ever(tmp_path):
    """`python -m flexcart_tools.cli` with PYTHONPATH at a checkout without its .venv re-executed
    itself for ever, silent, at 100 % of a core (and out of reach of `timeout`, whose signal
    each new image reset)."""
    import shutil
    import signal
    shutil.copytree(ROOT / 'tools' / 'flexcart_tools', tmp_path / 'tools' / 'flexcart_tools',
                    ignore=shutil.ignore_patterns('__pycache__'))
    env = {k: v for k, v in os.environ.items() if k not in ('_ROS_WHEELS_BOOTSTRAP_COMPLETE', 'FLEXCART_ENV')}
    env['PYTHONPATH'] = f'{tmp_path / "tools"}:{env.get("PYTHONPATH", "")}'
    proc = subprocess.Popen([os.path.realpath(shutil.which('python3')), '-m', 'flexcart_tools.cli', 'model'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 2 and err.count('\n') == 1, err
    assert err.startswith('flexcart: error: ') and f'the environment of {tmp_path}' in err, err
