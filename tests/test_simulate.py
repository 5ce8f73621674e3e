"""Closed-loop simulation: the linear loop against python-control, the rig against the lockstep
contract, saturation at the D/A code of 5 V, end stops."""
import json
import subprocess
from pathlib import Path

import control
import numpy as np
import pytest

from flexcart_core.params import load_params
from flexcart_core.model import g1
from flexcart_core.quantizers import counts_to_position
from flexcart_core.rig import Rig
from flexcart_core.pd import PD_FORMS, DiscretePD
from flexcart_core.simulate import simulate, simulate_rig

ROOT = Path(__file__).resolve().parents[1]
KP, KD, TAU = 20.0, 1.0, 0.005
STOP = 0.407
LSB = 20.0 / 4096


@pytest.fixture(scope='module')
def params():
    return load_params()


def _pd_tf(form):
    s = control.tf('s')
    return KP + KD * s / (TAU * s + 1) if form == 'filtered-derivative' else (KP + KD * s) / (TAU * s + 1)


@pytest.mark.parametrize('form', PD_FORMS)
def test_linear_loop_matches_python_control_feedback(params, form):
    res = simulate(params, KP, KD, setpoint=0.01, duration=4.0, fidelity='linear', pd_form=form)
    G = g1(params)
    C = _pd_tf(form)
    T = control.feedback(C * G, 1)
    U = control.feedback(C, G)
    y = control.forced_response(T, res.t, np.full(res.t.size, 0.01)).outputs
    u = control.forced_response(U, res.t, np.full(res.t.size, 0.01)).outputs
    assert np.max(np.abs(res.position[:, -1] - y)) < 1e-6 * 0.01
    assert np.max(np.abs(res.command[1:] - u[1:])) < 1e-5
    # At t = 0+ the whole step goes through the PD: Kp r + (Kd/tau) r = 2.2 V for r = 1 cm
    if form == 'filtered-derivative':
        assert res.command[0] == pytest.approx(0.01 * (KP + KD / TAU))


def test_linear_loop_with_derivative_on_measurement_matches_its_transfer_function(params):
    res = simulate(params, KP, KD, setpoint=0.01, duration=4.0, fidelity='linear', derivative_on='measurement')
    s = control.tf('s')
    G = g1(params)
    T = KP * G / (1 + G * (KP + KD * s / (TAU * s + 1)))
    y = control.forced_response(T, res.t, np.full(res.t.size, 0.01)).outputs
    assert np.max(np.abs(res.position[:, -1] - y)) < 1e-6 * 0.01
    assert res.command[0] == pytest.approx(KP * 0.01)   # no kick


def test_linear_sampled_stepinfo_agrees_with_exact(params):
    res = simulate(params, KP, KD, setpoint=0.01, duration=8.0, fidelity='linear')
    info, exact = res.stepinfo(), res.exact_stepinfo
    assert info['SettlingTime'] == pytest.approx(exact['SettlingTime'], abs=2e-4)
    assert info['RiseTime'] == pytest.approx(exact['RiseTime'], abs=2e-4)
    assert abs(res.sse) < 1e-6


def test_rig_loop_is_the_lockstep_contract_sample_for_sample(params):
    """The offline equivalent written out as in the shared brief, against simulate()."""
    res = simulate(params, KP, KD, setpoint=0.05, duration=2.0, fidelity='rig')
    rig = Rig(params, dt=0.001)
    pd = DiscretePD(KP, KD, tau=TAU, dt=0.002, voltage_limit=5.0)
    positions, commands = [rig.state().position], []
    for k in range(2000):
        if k % 2 == 0:
            u = pd.update(0.05, counts_to_position(rig.encoder_counts()[-1], params))
        commands.append(u)
        rig.step(u)
        positions.append(rig.state().position)
    assert np.array_equal(res.position, np.array(positions))
    assert np.array_equal(res.command[:-1], np.array(commands))
    # the command only changes on controller samples (k even)
    changes = np.flatnonzero(np.diff(res.command) != 0) + 1
    assert changes.size > 10 and np.all(changes % 2 == 0)


def test_rig_small_step_approaches_the_linear_loop(params):
    lin = simulate(params, KP, KD, setpoint=0.01, duration=5.0, fidelity='linear')
    rig = simulate(params, KP, KD, setpoint=0.01, duration=5.0, fidelity='rig')
    assert not rig.saturated and not rig.reached_end_stop
    # quantization (D/A dead zone of half an LSB ~ 0.12 mm of error at Kp = 20) stays below 1 %
    assert np.max(np.abs(rig.position[:, -1] - lin.position[:, -1])) < 0.01 * 0.01
    # sampling alone converges to the continuous loop as the rates go up
    errs = []
    for rate in (500.0, 2000.0):
        only_sampled = simulate_rig(params, KP, KD, setpoint=0.01, duration=5.0, plant_rate=2 * rate,
                                    controller_rate=rate, dac_quantization=False, saturation=False,
                                    end_stops=False, encoder_quantization=False)
        y = only_sampled.position[::int(2 * rate / 1000), -1]
        errs.append(np.max(np.abs(y - lin.position[:, -1])) / 0.01)
    assert errs[0] < 2e-3
    assert errs[1] < errs[0] / 3


def test_big_step_saturates_at_exactly_the_5_volt_dac_code(params):
    res = simulate(params, KP, KD, setpoint=0.1, duration=1.0, fidelity='rig')
    assert res.saturated and res.peak_command > 15.0      # (Kp + Kd/tau) r ~ 18 V asked
    assert np.max(res.dac_code) == 1024                    # 5 V / (20 V / 4096)
    assert np.max(res.voltage) == 5.0 == 1024 * LSB
    assert np.max(res.command) == 5.0
    assert res.over_current and res.peak_current <= 5.0 / 2.6
    assert res.peak_power == pytest.approx(np.max(np.abs(res.voltage * res.current)))


def test_linear_big_step_reports_the_supply_exceeded_without_clipping(params):
    res = simulate(params, KP, KD, setpoint=0.1, duration=1.0, fidelity='linear')
    assert res.saturated and res.peak_voltage == pytest.approx(0.1 * (KP + KD / TAU))


def test_step_beyond_the_travel_holds_the_carts_at_the_stop(params):
    res = simulate(params, KP, KD, setpoint=0.6, duration=4.0, fidelity='rig')
    assert np.max(res.position) <= STOP
    assert res.reached_end_stop
    assert np.all(res.position[-500:] == STOP)
    assert np.all(res.velocity[-500:] == 0.0)
    assert np.all(res.at_end_stop[-500:])
    # the PD keeps pushing (error 0.19 m -> 3.9 V), the stalled motor draws V/Ra
    assert res.current[-1] == pytest.approx(res.voltage[-1] / 2.6, rel=1e-9)


def test_setpoint_is_relative_to_the_start_position(params):
    res = simulate(params, KP, KD, setpoint=0.05, duration=5.0, fidelity='rig', initial_position=-0.2)
    assert res.target == pytest.approx(-0.15)
    assert res.final_position == pytest.approx(-0.15, abs=5e-4)
    assert res.counts[0].tolist() == [0, 0]


def test_bad_arguments_raise(params):
    with pytest.raises(ValueError):
        simulate(params, KP, KD, fidelity='exact')
    with pytest.raises(ValueError):
        simulate(params, KP, KD, fidelity='rig', plant_rate=1000, controller_rate=300)


def _cli(*args):
    return subprocess.run([str(ROOT / 'tools' / 'flexcart'), *args], capture_output=True, text=True, timeout=120)


def test_cli_writes_the_figure_and_json(tmp_path):
    p = _cli('simulate', '--kp', '20', '--kd', '1', '--setpoint', '0.1', '--duration', '2', '--fidelity', 'rig',
             '--out', str(tmp_path), '--json')
    assert p.returncode == 0, p.stderr
    data = json.loads(p.stdout)
    assert data['saturated'] is True and data['over_current'] is True
    assert data['peak_voltage'] == 5.0
    assert set(data['stepinfo']) >= {'RiseTime', 'SettlingTime', 'Overshoot', 'Peak'}
    assert (tmp_path / 'simulate.png').stat().st_size > 10000


def test_cli_bad_input_is_one_line_error():
    p = _cli('simulate', '--kp', '20', '--kd', '1', '--duration', '-1')
    assert p.returncode == 2
    assert p.stderr.strip().startswith('flexcart: error:') and len(p.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize('form,derivative_on', [('filtered-pd', 'error'), ('filtered-derivative', 'measurement'),
                                                ('filtered-pd', 'measurement')])
def test_sampled_loop_of_every_pd_variant_approaches_its_continuous_loop(params, form, derivative_on):
    lin = simulate(params, KP, KD, setpoint=0.01, duration=4.0, fidelity='linear', pd_form=form,
                   derivative_on=derivative_on)
    only_sampled = simulate_rig(params, KP, KD, setpoint=0.01, duration=4.0, pd_form=form,
                                derivative_on=derivative_on, dac_quantization=False, saturation=False,
                                end_stops=False, encoder_quantization=False)
    assert np.max(np.abs(only_sampled.position[:, -1] - lin.position[:, -1])) < 2e-3 * 0.01


def test_three_cart_linear_loop_matches_python_control(params):
    from flexcart_core.params import with_n_carts
    p3 = with_n_carts(params, 3)
    res = simulate(p3, KP, KD, setpoint=0.01, duration=4.0, fidelity='linear')
    T = control.feedback(_pd_tf('filtered-derivative') * g1(p3), 1)
    y = control.forced_response(T, res.t, np.full(res.t.size, 0.01)).outputs
    assert res.position.shape[1] == 3
    assert np.max(np.abs(res.position[:, -1] - y)) < 1e-6 * 0.01
