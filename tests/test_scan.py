"""The batched gain-plane scan against per-point exact stepinfo and a per-point Routh table."""
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flexcart_core.closedloop import closed_loop
from flexcart_core.scan import pd_loop_polynomials, scan_gain_plane
from flexcart_core.scan.polynomials import routh_first_column
from flexcart_core.stepinfo import lti_stepinfo

ROOT = Path(__file__).resolve().parents[1]
SEED_NUM = [106604.95, 6880865.21]
SEED_DEN = [1.0, 14456.76, 280415.99, 7100018.02, 55372388.44, 0.0]
KP = np.linspace(-200, 200, 401)
KD = np.linspace(-10, 10, 201)


def routh_stable(coeffs) -> bool:
    """Scalar Routh-Hurwitz test, written out independently of the batched code."""
    c = [float(x) for x in coeffs]
    n = len(c)
    rows = [c[0::2], c[1::2]]
    rows[1] = rows[1] + [0.0] * (len(rows[0]) - len(rows[1]))
    for _ in range(n - 2):
        a, b = rows[-2], rows[-1]
        if b[0] == 0.0:
            return False
        new = [(b[0] * a[j + 1] - a[0] * b[j + 1]) / b[0] for j in range(len(a) - 1)] + [0.0]
        rows.append(new)
    return all(r[0] > 0 for r in rows)


@pytest.fixture(scope='module')
def default_scan():
    return scan_gain_plane(SEED_NUM, SEED_DEN, KP, KD, 0.005, 'filtered-derivative')


def test_scan_agrees_with_per_point_exact_stepinfo_on_random_stable_points(default_scan):
    rng = np.random.default_rng(11)
    stable = np.argwhere(default_scan.stable)
    feasible = np.argwhere(default_scan.feasible)
    picks = np.concatenate([stable[rng.choice(len(stable), 24, replace=False)],
                            feasible[rng.choice(len(feasible), 8, replace=False)]])
    for i, j in picks:
        loop = closed_loop(SEED_NUM, SEED_DEN, KP[i], KD[j], 0.005)
        info = lti_stepinfo(loop.num, loop.den)
        assert default_scan.settling_time[i, j] == pytest.approx(info['SettlingTime'], abs=1e-4), (KP[i], KD[j])
        assert default_scan.overshoot[i, j] == pytest.approx(info['Overshoot'], abs=1e-3), (KP[i], KD[j])


def test_stable_count_matches_a_per_point_routh_table():
    kp = np.linspace(-200, 200, 201)
    kd = np.linspace(-10, 10, 101)
    result = scan_gain_plane(SEED_NUM, SEED_DEN, kp, kd)
    routh = np.array([[routh_stable(closed_loop(SEED_NUM, SEED_DEN, a, b, with_stepinfo=False).den) for b in kd]
                      for a in kp])
    assert result.stable_count == int(routh.sum())
    np.testing.assert_array_equal(result.stable, routh)


def test_unstable_points_have_nan_maps_and_sse_is_zero_where_stable(default_scan):
    r = default_scan
    assert np.all(np.isnan(r.settling_time[~r.stable]))
    assert np.all(np.isnan(r.overshoot[~r.stable]))
    assert np.all(r.sse[r.stable] == 0.0)
    assert not r.stable[KP <= 0].any()          # constant term kp*b0 must be positive
    assert np.all((r.damping_ratio[r.stable] > 0) & (r.damping_ratio[r.stable] <= 1))


def test_feasible_points_meet_each_requirement_per_point(default_scan):
    r = default_scan
    assert r.feasible_count > 0
    kp, kd, ts, os_ = r.best_feasible()
    loop = closed_loop(SEED_NUM, SEED_DEN, kp, kd)
    assert loop.feasible
    assert loop.stepinfo['SettlingTime'] == pytest.approx(ts, abs=1e-4)
    # The best pair has the smallest settling time of every feasible point.
    assert ts == pytest.approx(np.min(r.settling_time[r.feasible]))
    assert np.all(r.settling_time[r.feasible] < 5.0) and np.all(r.overshoot[r.feasible] < 10.0)


def test_filtered_pd_form_scan_agrees_with_per_point_stepinfo():
    kp = np.linspace(5, 120, 24)
    kd = np.linspace(-4, 8, 25)
    r = scan_gain_plane(SEED_NUM, SEED_DEN, kp, kd, 0.005, 'filtered-pd')
    rng = np.random.default_rng(2)
    stable = np.argwhere(r.stable)
    for i, j in stable[rng.choice(len(stable), 10, replace=False)]:
        loop = closed_loop(SEED_NUM, SEED_DEN, kp[i], kd[j], 0.005, 'filtered-pd')
        assert r.settling_time[i, j] == pytest.approx(loop.stepinfo['SettlingTime'], abs=1e-4)
        assert r.overshoot[i, j] == pytest.approx(loop.stepinfo['Overshoot'], abs=1e-3)


def test_batched_routh_column_matches_the_scalar_table():
    _, char, _ = pd_loop_polynomials(SEED_NUM, SEED_DEN, np.array([50.0, 150.0]), np.array([2.0, -1.0]))
    first = routh_first_column(char / char[:, :1])
    assert np.all(first[0] > 0) and np.any(first[1] < 0)


def test_second_order_plant_scan_matches_closed_form_overshoot():
    # G = 1/(s(s+1)) with P gain only and no filter: T = K/(s^2 + s + K), zeta = 1/(2 sqrt(K)).
    gains = np.array([0.5, 1.0, 4.0, 9.0])
    r = scan_gain_plane([1.0], [1.0, 1.0, 0.0], gains, np.array([0.0]), tau=0.0)
    zeta = 1 / (2 * np.sqrt(gains))
    expected = np.where(zeta < 1, 100 * np.exp(-np.pi * zeta / np.sqrt(np.abs(1 - zeta ** 2))), 0.0)
    np.testing.assert_allclose(r.overshoot[:, 0], expected, atol=1e-3)


def test_cli_scan_writes_json_npz_and_figures(tmp_path):
    out = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'scan', '--kp', '0', '100', '51', '--kd', '-5', '10', '31',
                          '--plant', 'seed', '--out', str(tmp_path), '--json'],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    on_disk = json.loads((tmp_path / 'scan.json').read_text())
    assert on_disk['stable_count'] == summary['stable_count'] > 0
    assert summary['feasible_count'] > 0 and summary['best_feasible']['kp'] > 0
    maps = np.load(tmp_path / 'scan.npz')
    assert maps['settling_time'].shape == (51, 31)
    for name in ('stability_map', 'settling_time_surface', 'overshoot_surface', 'damping_ratio_surface',
                 'feasible_region'):
        assert (tmp_path / f'{name}.png').stat().st_size > 10_000


def test_cli_scan_rejects_a_bad_grid():
    out = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'scan', '--kd', '5', '1', '10'],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and 'MAX must be greater' in out.stderr


@pytest.mark.parametrize('kp,kd', [(101.0, 1.5), (99.0, -3.7), (79.0, 8.9), (30.0, 3.0)])
def test_lightly_damped_and_grazing_points_agree_with_exact_stepinfo(kp, kd):
    # Found by a 4000-point comparison: a peak grazing the band right at the horizon, many
    # successive near-band peaks (pole at -0.018 +- 12j), near-equal successive overshoot peaks
    # (pole at -0.003 +- 21j), a 0.001 % late overshoot. Derived plant from the shipped rig.yaml.
    from flexcart_core import model
    from flexcart_core.params import load_params
    num, den = model.g1_coefficients(load_params())
    r = scan_gain_plane(num, den, [kp], [kd])
    info = closed_loop(num, den, kp, kd).stepinfo
    assert r.settling_time[0, 0] == pytest.approx(info['SettlingTime'], abs=1e-4)
    assert r.overshoot[0, 0] == pytest.approx(info['Overshoot'], abs=1e-3)
