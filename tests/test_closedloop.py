"""The PD closed loop: characteristic polynomial by hand, Routh-Hurwitz stability, SSE, spec."""
import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flexcart_core.closedloop import closed_loop
from flexcart_core.pd import PD_FORMS, controller_coefficients

ROOT = Path(__file__).resolve().parents[1]
SEED_NUM = [106604.95, 6880865.21]
SEED_DEN = [1.0, 14456.76, 280415.99, 7100018.02, 55372388.44, 0.0]


def routh_stable(coeffs) -> bool:
    """Routh-Hurwitz: all first-column entries of the Routh table positive (leading coeff > 0).

    A zero in the first column means a root on or beyond the imaginary axis: not stable."""
    c = np.asarray(coeffs, dtype=float)
    if c[0] < 0:
        c = -c
    n = c.size
    width = (n + 1) // 2
    table = np.zeros((n, width))
    table[0, :len(c[0::2])] = c[0::2]
    table[1, :len(c[1::2])] = c[1::2]
    for i in range(2, n):
        if table[i - 1, 0] == 0.0:
            return False
        for j in range(width - 1):
            table[i, j] = (table[i - 1, 0] * table[i - 2, j + 1] - table[i - 2, 0] * table[i - 1, j + 1]) / table[i - 1, 0]
    return bool(np.all(table[:, 0] > 0.0))


def hand_characteristic_polynomial(kp, kd, tau):
    """(tau s + 1) * den + ((kp tau + kd) s + kp) * (b1 s + b0), written out term by term."""
    a5, a4, a3, a2, a1, a0 = SEED_DEN
    b1, b0 = SEED_NUM
    c1 = kp * tau + kd
    return np.array([
        tau * a5,
        tau * a4 + a5,
        tau * a3 + a4,
        tau * a2 + a3,
        tau * a1 + a2 + c1 * b1,
        tau * a0 + a1 + c1 * b0 + kp * b1,
        a0 + kp * b0,
    ])


def test_routh_helper_itself_on_known_polynomials():
    assert routh_stable([1, 3, 3, 1])            # (s+1)^3
    assert not routh_stable([1, 1, 1, 2])        # s^3 + s^2 + s + 2: a RHP pair
    assert not routh_stable([1, 0, 4])           # s^2 + 4: imaginary axis
    assert not routh_stable([1, 1, 0])           # pole at 0


def test_characteristic_polynomial_matches_the_hand_expansion():
    loop = closed_loop(SEED_NUM, SEED_DEN, 80.0, 3.0, 0.005)
    np.testing.assert_allclose(loop.den, hand_characteristic_polynomial(80.0, 3.0, 0.005), rtol=1e-14)
    # Closed-loop numerator: ((kp tau + kd) s + kp) (b1 s + b0).
    c1 = 80.0 * 0.005 + 3.0
    np.testing.assert_allclose(loop.num, [c1 * SEED_NUM[0], c1 * SEED_NUM[1] + 80.0 * SEED_NUM[0], 80.0 * SEED_NUM[1]],
                               rtol=1e-14)


def test_filtered_pd_form_puts_the_filter_on_both_terms():
    num, den = controller_coefficients(7.0, 2.0, 0.01, 'filtered-pd')
    np.testing.assert_array_equal(num, [2.0, 7.0])
    np.testing.assert_array_equal(den, [0.01, 1.0])
    num, den = controller_coefficients(7.0, 2.0, 0.01, 'filtered-derivative')
    np.testing.assert_allclose(num, [2.07, 7.0])


def test_stability_agrees_with_routh_hurwitz_over_random_gains():
    rng = np.random.default_rng(3)
    kps = rng.uniform(-200, 200, 400)
    kds = rng.uniform(-10, 10, 400)
    stable_seen = 0
    for form in PD_FORMS:
        for kp, kd in zip(kps, kds):
            loop = closed_loop(SEED_NUM, SEED_DEN, kp, kd, 0.005, form, with_stepinfo=False)
            assert loop.stable == routh_stable(loop.den), (kp, kd, form)
            stable_seen += loop.stable
    assert stable_seen > 50       # the sample does cover the stable region


def test_negative_kp_and_zero_kp_are_unstable():
    # Constant term of the characteristic polynomial is kp*b0: Routh needs it positive.
    assert not closed_loop(SEED_NUM, SEED_DEN, -1.0, 1.0).stable
    assert not closed_loop(SEED_NUM, SEED_DEN, 0.0, 1.0).stable


def test_sse_is_zero_at_every_stable_point_sampled():
    rng = np.random.default_rng(5)
    count = 0
    for kp, kd in zip(rng.uniform(0.5, 200, 300), rng.uniform(-10, 10, 300)):
        loop = closed_loop(SEED_NUM, SEED_DEN, kp, kd, with_stepinfo=False)
        if loop.stable:
            count += 1
            assert loop.sse == 0.0
            assert loop.tf.dcgain() == pytest.approx(1.0, rel=1e-12)
    assert count > 30


def test_hand_checked_loop_on_a_type_one_second_order_plant():
    # G = 1/(s(s+1)), P only (Kd = 0, tau = 0): T = 1/(s^2 + s + 1), zeta = 0.5, wn = 1.
    loop = closed_loop([1.0], [1.0, 1.0, 0.0], 1.0, 0.0, tau=0.0)
    np.testing.assert_allclose(loop.den, [1.0, 1.0, 1.0])
    assert loop.stable and loop.sse == 0.0
    zeta = 0.5
    assert loop.stepinfo['Overshoot'] == pytest.approx(100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)), abs=1e-3)
    assert loop.stepinfo['PeakTime'] == pytest.approx(math.pi / math.sqrt(0.75), abs=1e-4)
    # Ts of zeta = 0.5, wn = 1 is about 8.1 s and OS 16.3 %: fails both, SSE is met.
    assert loop.stepinfo['SettlingTime'] == pytest.approx(8.0, abs=0.3)
    assert loop.meets_spec == {'settling': False, 'overshoot': False, 'sse': True}


def test_non_type_one_plant_has_the_final_value_theorem_error():
    # G = 2/(s+1), P gain 3: T(0) = 6/7, e_ss = 1/7.
    loop = closed_loop([2.0], [1.0, 1.0], 3.0, 0.0, tau=0.0)
    assert loop.sse == pytest.approx(1.0 / 7.0, rel=1e-14)
    assert loop.meets_spec['sse'] is False


def test_cli_closed_loop_json_reports_the_contract_fields():
    out = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'closed-loop', '--kp', '50', '--kd', '2', '--plant', 'seed',
                          '--json'], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data['stable'] is True
    assert len(data['poles']) == 6
    assert data['sse'] == 0.0
    assert data['meets_spec'] == {'settling': True, 'overshoot': True, 'sse': True}
    assert set(data['stepinfo']) >= {'RiseTime', 'SettlingTime', 'Overshoot', 'Peak'}


def test_cli_closed_loop_bad_tau_is_a_one_line_error():
    out = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'closed-loop', '--kp', '50', '--kd', '2', '--tau', '-1'],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.strip().count('\n') == 0 and 'tau' in out.stderr


def test_the_two_pd_forms_differ_by_a_kd_shift_of_kp_tau():
    # (Kp + Kd s)/(tau s + 1) = Kp + (Kd - Kp tau) s/(tau s + 1): same loop, Kd shifted by Kp*tau.
    a = closed_loop(SEED_NUM, SEED_DEN, 40.0, 1.8, 0.005, 'filtered-derivative')
    b = closed_loop(SEED_NUM, SEED_DEN, 40.0, 1.8 + 40.0 * 0.005, 0.005, 'filtered-pd')
    np.testing.assert_allclose(a.den, b.den, rtol=1e-13)
    assert a.stepinfo['SettlingTime'] == pytest.approx(b.stepinfo['SettlingTime'], abs=1e-9)
