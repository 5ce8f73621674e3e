"""Monte Carlo robustness and the robust gain choice."""
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flexcart_core import model
from flexcart_core.params import load_params
from flexcart_core.closedloop import closed_loop
from flexcart_core.errors import FlexcartError
from flexcart_core.robust import design_gains, parse_uncertainty, robust_check, sample_plants

ROOT = Path(__file__).resolve().parents[1]
ZERO = {'masses': 0.0, 'spring_stiffness': 0.0, 'spring_damping': 0.0, 'armature_resistance': 0.0}


@pytest.fixture(scope='module')
def params():
    return load_params()


def test_zero_width_uncertainty_reproduces_the_nominal_loop(params):
    num, den = model.g1_coefficients(params)
    nominal = closed_loop(num, den, 40.0, 1.8)
    rep = robust_check(params, 40.0, 1.8, samples=20, seed=1, uncertainty=ZERO)
    assert rep['samples'] == 20
    assert rep['fraction_stable'] == 1.0 and rep['fraction_all'] == 1.0
    w = rep['worst_case']
    assert w['settling_time'] == pytest.approx(nominal.stepinfo['SettlingTime'], abs=1e-6)
    assert w['overshoot'] == pytest.approx(nominal.stepinfo['Overshoot'], abs=1e-6)


def test_zero_width_on_a_nominally_failing_pair_gives_zero_share(params):
    num, den = model.g1_coefficients(params)
    nominal = closed_loop(num, den, 100.0, 5.0)       # stable, overshoot about 40 %
    assert nominal.stable and not nominal.meets_spec['overshoot']
    rep = robust_check(params, 100.0, 5.0, samples=10, uncertainty=ZERO)
    assert rep['fraction_stable'] == 1.0 and rep['fraction_overshoot'] == 0.0 and rep['fraction_all'] == 0.0


def test_negative_kp_is_unstable_for_every_sample(params):
    # The characteristic polynomial's constant term is Kp*b0 with b0 > 0 for every sample.
    rep = robust_check(params, -10.0, 1.0, samples=200, seed=3)
    assert rep['fraction_stable'] == 0.0 and rep['fraction_all'] == 0.0
    assert rep['worst_case']['unstable_samples'] == 200


def test_samples_stay_inside_the_uniform_bounds_and_are_seeded(params):
    a = sample_plants(params, 300, seed=7)
    b = sample_plants(params, 300, seed=7)
    np.testing.assert_array_equal(a.num, b.num)
    masses = np.array([v['masses'] for v in a.values])
    nominal = np.array(params.masses)
    assert np.all(np.abs(masses / nominal - 1) <= 0.10 + 1e-12)
    damping = np.array([v['spring_damping'][0] for v in a.values])
    assert np.all(np.abs(damping / params.spring_damping[0] - 1) <= 0.20 + 1e-12)
    assert np.max(np.abs(damping / params.spring_damping[0] - 1)) > 0.15   # the full width is used
    # Each sample's G1 is the physics model of its own parameters.
    num, den = model.g1_coefficients(params.replace(**a.values[5]))
    np.testing.assert_allclose(a.num[5], num)
    np.testing.assert_allclose(a.den[5], den)


def test_sample_fractions_agree_with_per_sample_closed_loops(params):
    rep = robust_check(params, 55.0, 0.5, samples=40, seed=5)
    plants = sample_plants(params, 40, seed=5)
    meets = [closed_loop(plants.num[k], plants.den[k], 55.0, 0.5).feasible for k in range(40)]
    assert rep['fraction_all'] == pytest.approx(np.mean(meets))


def test_parse_uncertainty_rejects_unknown_keys_and_bad_widths(params):
    assert parse_uncertainty(['masses=0.05'], params)['masses'] == 0.05
    with pytest.raises(FlexcartError):
        parse_uncertainty(['nonsense=0.1'], params)
    with pytest.raises(FlexcartError):
        parse_uncertainty(['masses=1.5'], params)
    with pytest.raises(FlexcartError):
        parse_uncertainty(['masses'], params)


def test_design_picks_the_largest_share_then_the_shortest_nominal_settling(params):
    num, den = model.g1_coefficients(params)
    kp = np.linspace(10, 60, 11)
    kd = np.linspace(-2, 6, 9)
    d = design_gains(num, den, params, kp, kd, samples=30, seed=2)
    share = np.nan_to_num(d.share, nan=-1.0)
    assert d.best_share == share.max()
    ties = share == share.max()
    assert d.nominal_settling_time == pytest.approx(np.min(d.nominal_settling[ties]))
    assert d.nominal_feasible[list(kp).index(d.kp), list(kd).index(d.kd)]


def test_cli_robust_json_reports_samples_and_fractions():
    out = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'robust', '--kp', '40', '--kd', '1.8', '--samples', '50',
                          '--json'], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data['samples'] == 50
    for key in ('fraction_stable', 'fraction_settling', 'fraction_overshoot', 'fraction_sse', 'fraction_all'):
        assert 0.0 <= data[key] <= 1.0
    assert 'worst_case' in data


def test_cli_design_writes_the_choice_and_the_figure(tmp_path):
    out = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'design', '--kp', '10', '60', '6', '--kd', '-2', '6', '5',
                          '--samples', '20', '--out', str(tmp_path), '--json'], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data['kp'] is not None and data['kd'] is not None
    assert json.loads((tmp_path / 'design.json').read_text())['kp'] == data['kp']
    assert (tmp_path / 'robust_region.png').stat().st_size > 10_000
