"""lti_stepinfo / sampled_stepinfo against responses with closed-form answers."""
import math

import numpy as np
import pytest

from flexcart_core.stepinfo import FIELDS, lti_stepinfo, sampled_stepinfo

T_TOL = 1e-4     # s
PP_TOL = 1e-3    # percentage points


def _last_band_exit(y_closed, t_end, band, y_final=1.0, n=2_000_001):
    """Independent settling time: dense grid of the closed form, then bisection on it."""
    t = np.linspace(0.0, t_end, n)
    outside = np.flatnonzero(np.abs(y_closed(t) - y_final) > band)
    a, b = t[outside[-1]], t[outside[-1] + 1]
    sign = 1.0 if y_closed(np.array([a]))[0] > y_final else -1.0
    f = lambda x: (y_closed(np.array([x]))[0] - y_final) * sign - band
    for _ in range(200):
        m = 0.5 * (a + b)
        if f(m) > 0:
            a = m
        else:
            b = m
    return 0.5 * (a + b)


@pytest.mark.parametrize('tau', [0.01, 1.0, 7.5])
def test_first_order_rise_and_settling_are_tau_ln9_and_tau_ln50(tau):
    info = lti_stepinfo([3.0], [tau, 1.0])      # gain 3: metrics are relative to the final value
    assert info['RiseTime'] == pytest.approx(tau * math.log(9.0), abs=T_TOL)
    assert info['SettlingTime'] == pytest.approx(tau * math.log(50.0), abs=T_TOL)
    assert info['Overshoot'] == pytest.approx(0.0, abs=PP_TOL)
    assert info['Undershoot'] == pytest.approx(0.0, abs=PP_TOL)
    assert info['SettlingMin'] == pytest.approx(2.7, rel=1e-9)
    assert info['SettlingMax'] == pytest.approx(3.0, rel=1e-9)
    assert info['Peak'] == pytest.approx(3.0, rel=1e-9)
    assert info['PeakTime'] == math.inf   # approached only as t -> inf


def test_slow_first_order_pole_time_constant_1000_s_uses_a_long_enough_horizon():
    info = lti_stepinfo([1.0], [1000.0, 1.0])
    assert info['RiseTime'] == pytest.approx(1000.0 * math.log(9.0), abs=T_TOL)
    assert info['SettlingTime'] == pytest.approx(1000.0 * math.log(50.0), abs=T_TOL)


@pytest.mark.parametrize('zeta,wn', [(0.1, 3.0), (0.3, 2.0), (0.5, 10.0), (0.7, 1.0)])
def test_underdamped_second_order_matches_closed_form(zeta, wn):
    wd = wn * math.sqrt(1 - zeta ** 2)
    phi = math.acos(zeta)

    def y(t):
        return 1.0 - np.exp(-zeta * wn * t) / math.sqrt(1 - zeta ** 2) * np.sin(wd * t + phi)

    info = lti_stepinfo([wn ** 2], [1.0, 2 * zeta * wn, wn ** 2])
    os_pct = 100.0 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2))
    assert info['Overshoot'] == pytest.approx(os_pct, abs=PP_TOL)
    assert info['PeakTime'] == pytest.approx(math.pi / wd, abs=T_TOL)
    assert info['Peak'] == pytest.approx(1 + os_pct / 100, abs=1e-9)
    assert info['SettlingMax'] == pytest.approx(1 + os_pct / 100, abs=1e-9)
    # SettlingMin: the lower of the 90 % point (where "risen" starts) and the first minimum after
    # the peak, at 2*pi/wd.
    assert info['SettlingMin'] == pytest.approx(min(0.9, 1 - math.exp(-zeta * wn * 2 * math.pi / wd)), abs=1e-9)
    t_end = 12.0 / (zeta * wn)
    assert info['SettlingTime'] == pytest.approx(_last_band_exit(y, t_end, 0.02), abs=T_TOL)
    # Rise time from the closed form by bisection (monotone on [0, pi/wd]).
    def first_cross(level):
        a, b = 0.0, math.pi / wd
        for _ in range(200):
            m = 0.5 * (a + b)
            if y(np.array([m]))[0] < level:
                a = m
            else:
                b = m
        return a
    assert info['RiseTime'] == pytest.approx(first_cross(0.9) - first_cross(0.1), abs=T_TOL)
    assert info['Undershoot'] == pytest.approx(0.0, abs=PP_TOL)


def test_non_minimum_phase_zero_gives_the_closed_form_undershoot():
    # (1 - s)/(s + 1)^2: y = 1 - e^-t - 2 t e^-t (a repeated pole), minimum at t = 0.5.
    info = lti_stepinfo([-1.0, 1.0], [1.0, 2.0, 1.0])
    y_min = 1.0 - 2.0 * math.exp(-0.5)
    assert info['Undershoot'] == pytest.approx(-100.0 * y_min, abs=PP_TOL)
    assert info['Overshoot'] == pytest.approx(0.0, abs=PP_TOL)
    y = lambda t: 1.0 - np.exp(-t) - 2.0 * t * np.exp(-t)
    assert info['SettlingTime'] == pytest.approx(_last_band_exit(y, 20.0, 0.02), abs=T_TOL)


def test_triple_repeated_pole_settling_time():
    # 1/(s+1)^3: y = 1 - e^-t (1 + t + t^2/2); settles when e^-t (1 + t + t^2/2) = 0.02.
    info = lti_stepinfo([1.0], [1.0, 3.0, 3.0, 1.0])
    y = lambda t: 1.0 - np.exp(-t) * (1 + t + t ** 2 / 2)
    assert info['SettlingTime'] == pytest.approx(_last_band_exit(y, 30.0, 0.02), abs=T_TOL)


def test_negative_dc_gain_measures_overshoot_in_the_direction_of_the_step():
    zeta, wn = 0.3, 2.0
    info = lti_stepinfo([-2.0 * wn ** 2], [1.0, 2 * zeta * wn, wn ** 2])
    assert info['Overshoot'] == pytest.approx(100.0 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)),
                                              abs=PP_TOL)
    assert info['Peak'] == pytest.approx(2.0 * (1 + math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2))))


@pytest.mark.parametrize('den', [[1.0, -1.0], [1.0, 0.0, 4.0], [1.0, 1.0, 0.0], [1.0, -0.1, 4.0]])
def test_unstable_or_marginal_systems_give_nan_fields(den):
    info = lti_stepinfo([1.0], den)
    assert set(info) == set(FIELDS)
    assert all(math.isnan(v) for v in info.values())


def test_sampled_stepinfo_of_a_dense_first_order_record():
    t = np.linspace(0.0, 10.0, 100_001)
    y = 0.1 * (1.0 - np.exp(-t / 0.5))
    info = sampled_stepinfo(t, y, y_final=0.1)
    assert info['RiseTime'] == pytest.approx(0.5 * math.log(9.0), abs=1e-4)
    assert info['SettlingTime'] == pytest.approx(0.5 * math.log(50.0), abs=1e-4)
    assert info['Overshoot'] == pytest.approx(0.0, abs=1e-9)


def test_sampled_stepinfo_interpolates_and_uses_the_initial_offset():
    # Step from 1.0 to 2.0 with one overshooting sample.
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    y = np.array([1.0, 1.5, 2.2, 2.1, 2.0, 2.0, 2.0])
    info = sampled_stepinfo(t, y)
    assert info['Overshoot'] == pytest.approx(20.0)
    assert info['Peak'] == pytest.approx(1.2)          # relative to y_initial
    assert info['PeakTime'] == 2.0
    # 90 % (1.9) crossed between t=1 (1.5) and t=2 (2.2): t = 1 + 0.4/0.7; 10 % (1.1) at t = 0.2.
    assert info['RiseTime'] == pytest.approx(1 + 0.4 / 0.7 - 0.2)
    # Last sample outside the 0.02 band is t=3 (2.1); back in at t=4: 3 + 0.08/0.1.
    assert info['SettlingTime'] == pytest.approx(3.8)
    assert info['SettlingMax'] == pytest.approx(2.2)
    assert info['SettlingMin'] == pytest.approx(2.0)


def test_sampled_stepinfo_default_final_value_is_the_mean_of_the_last_percent():
    t = np.arange(1000) * 0.01
    y = np.ones(1000)
    y[:10] = 0.0
    y[-10:] = [1.0, 1.02, 0.98, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    info = sampled_stepinfo(t, y)
    assert info['Overshoot'] == pytest.approx(2.0)


def test_sampled_stepinfo_not_settled_at_the_end_reports_nan_settling_time():
    t = np.linspace(0, 1, 11)
    y = np.linspace(0, 1, 11)
    info = sampled_stepinfo(t, y, y_final=2.0)
    assert math.isnan(info['SettlingTime'])
    assert math.isnan(info['RiseTime'])
