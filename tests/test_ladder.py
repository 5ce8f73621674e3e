"""The ladder of fidelity: rungs agree exactly where they should; the graph rung equals the
offline rig sample for sample; the remedy removes the derivative kick."""
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flexcart_core.params import load_params
from flexcart_core.ladder import RUNG_NAMES, compare_runs
from flexcart_tools.graph.ladder_graph import run_ladder
from flexcart_core.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
KP, KD = 20.0, 1.0
LSB = 20.0 / 4096


@pytest.fixture(scope='module')
def params():
    return load_params()


def _by(rungs, number, variant='as designed', setpoint=None):
    return next(g for g in rungs if g.number == number and g.variant == variant
                and (setpoint is None or g.setpoint == setpoint))


@pytest.fixture(scope='module')
def offline(params):
    return run_ladder(params, KP, KD, setpoints=(0.01, 0.1), duration=2.0, graph='none',
                      remedy={'derivative_on': 'measurement', 'rate_limit': 0.2})


@pytest.mark.parametrize('variant', ['as designed', 'remedy'])
@pytest.mark.parametrize('setpoint', [0.01, 0.1])
def test_rungs_3_and_4_equal_the_rig_simulation_sample_for_sample(params, offline, variant, setpoint):
    kw = {} if variant == 'as designed' else dict(derivative_on='measurement', rate_limit=0.2)
    rig = simulate(params, KP, KD, setpoint=setpoint, duration=2.0, fidelity='rig', **kw)
    for number in (3, 4):
        res = _by(offline, number, variant, setpoint).result
        assert np.array_equal(res.position, rig.position)
        assert np.array_equal(res.counts, rig.counts)
        assert np.array_equal(res.command, rig.command)
    assert _by(offline, 3, variant, setpoint).row()['equals_rung4'] is True


def test_rung_1_is_the_linear_loop(params, offline):
    lin = simulate(params, KP, KD, setpoint=0.1, duration=2.0, fidelity='linear')
    assert np.array_equal(_by(offline, 1, setpoint=0.1).result.position, lin.position)


def test_rung_2_is_neither_quantized_nor_saturated(params, offline):
    res = _by(offline, 2, setpoint=0.1).result
    # (Kp + Kd (1 - e^-0.4)/dt) r = (20 + 164.84) * 0.1 V goes to the motor unclipped
    assert res.voltage[1] == pytest.approx(18.483997698, rel=1e-9)
    assert not float(res.voltage[1] / LSB).is_integer()
    rung3 = _by(offline, 3, setpoint=0.1).result
    assert rung3.voltage[1] == 5.0


def test_rung_3_passes_the_stop_where_rung_4_holds(params):
    rungs = run_ladder(params, KP, KD, setpoints=(0.6,), duration=3.0, graph='none')
    r3, r4 = _by(rungs, 3).result, _by(rungs, 4).result
    assert np.max(r3.position) > 0.5 and np.max(r4.position) == 0.407
    assert _by(rungs, 3).row()['equals_rung4'] is False


def test_remedy_removes_the_kick_and_keeps_the_current_below_1_amp(offline):
    designed = _by(offline, 4, 'as designed', 0.1).row()
    remedy = _by(offline, 4, 'remedy', 0.1)
    row = remedy.row()
    assert designed['over_current'] and designed['saturated']
    assert not row['over_current'] and not row['saturated']
    # first command: only Kp times the first rate-limited reference step, 20 * 0.2 m/s * 2 ms
    assert remedy.result.command[0] == pytest.approx(KP * 0.2 * 0.002)
    assert row['stepinfo']['SettlingTime'] < 5.0


def test_graph_rungs_are_listed_as_not_run_when_not_asked(offline):
    for g in offline:
        if g.number in (5, 6):
            assert g.status == 'not run' and g.result is None and g.note
            assert g.row()['stepinfo'] is None


def test_lockstep_graph_equals_the_offline_rig_sample_for_sample(params, tmp_path):
    # A saturating step: the D/A, the clamp and the lockstep timing all matter.
    rungs = run_ladder(params, KP, KD, setpoints=(0.1,), duration=1.0, graph='lockstep', bag_dir=tmp_path)
    g5 = _by(rungs, 5)
    assert g5.status == 'ok', g5.note
    offline = simulate(params, KP, KD, setpoint=0.1, duration=1.0, fidelity='rig')
    assert g5.result.t.size == offline.t.size == 1001
    assert np.array_equal(g5.result.position, offline.position)
    assert np.array_equal(g5.result.counts, offline.counts)
    assert np.array_equal(g5.result.current, offline.current)
    assert np.array_equal(g5.result.command[:-1], offline.command[:-1])
    assert g5.row()['equals_offline_rig'] is True
    assert compare_runs(g5.result, offline)['identical']


def test_cli_json_lists_every_rung(tmp_path):
    p = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'ladder', '--kp', '20', '--kd', '1', '--setpoint', '0.01',
                        '--duration', '1', '--graph', 'none', '--remedy', '--json', '--out', str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    names = [(g['rung'], g['name'], g['variant']) for g in doc['rungs']]
    assert [n for n, _, v in names if v == 'as designed'] == [1, 2, 3, 4, 5, 6]
    assert all(name == RUNG_NAMES[n] for n, name, _ in names)
    ok = [g for g in doc['rungs'] if g['status'] == 'ok']
    assert all(set(g['stepinfo']) >= {'RiseTime', 'SettlingTime', 'Overshoot'} and g['peak_current'] > 0 for g in ok)
    assert (tmp_path / 'ladder_designed.png').is_file() and (tmp_path / 'ladder_remedy.png').is_file()


def test_cli_rejects_a_zero_step():
    p = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'ladder', '--kp', '20', '--kd', '1', '--setpoint', '0'],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stderr.startswith('flexcart: error:')


def test_lockstep_graph_with_the_remedy_equals_the_offline_rig(params, tmp_path):
    # Derivative on the measurement + rate limit run by the controller node (SetpointShaper).
    remedy = {'derivative_on': 'measurement', 'rate_limit': 0.2}
    rungs = run_ladder(params, KP, KD, setpoints=(0.1,), duration=1.0, graph='lockstep', bag_dir=tmp_path,
                       remedy=remedy, include_designed=False)
    g5 = _by(rungs, 5, 'remedy')
    assert g5.status == 'ok', g5.note
    offline = simulate(params, KP, KD, setpoint=0.1, duration=1.0, fidelity='rig', **remedy)
    assert np.array_equal(g5.result.position, offline.position)
    assert np.array_equal(g5.result.command[:-1], offline.command[:-1])
    assert g5.result.command[0] == pytest.approx(KP * 0.2 * 0.002)
