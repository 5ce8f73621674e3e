"""DiscretePD and SetpointShaper against hand-computed values and the continuous law."""
import cmath
import math

import numpy as np
import pytest

from flexcart_core.pd import PD_FORMS, DiscretePD, SetpointShaper

DT, TAU = 0.002, 0.005
A_POLE = math.exp(-0.4)   # exp(-dt/tau) by hand: 0.670320046...


def test_filter_pole_is_the_matched_continuous_pole():
    pd = DiscretePD(20.0, 1.0)
    assert pd.pole == pytest.approx(0.6703200460356393, abs=1e-15)
    # not Tustin's 0.6667 nor backward Euler's 0.7143
    assert abs(pd.pole - (1 - 0.2) / (1 + 0.2)) > 3e-3


def test_filtered_derivative_step_response_hand_computed():
    kp, kd = 20.0, 1.0
    pd = DiscretePD(kp, kd)
    out = [pd.update(1.0, 0.0) for _ in range(6)]
    # Ramp-invariant: the step of e is seen over the preceding sample, so
    # u_k = Kp + Kd (1 - a)/dt a^k, with (1 - a)/dt = 164.8399769821804 1/s.
    first = kp + kd * 164.8399769821804
    expect = [kp + kd * (1 - A_POLE) / DT * A_POLE ** k for k in range(6)]
    assert pd.last_unsaturated == pytest.approx(expect[-1])
    pd2 = DiscretePD(kp, kd, voltage_limit=1e6)
    got = [pd2.update(1.0, 0.0) for _ in range(6)]
    assert got[0] == pytest.approx(first, rel=1e-12)
    assert got == pytest.approx(expect, rel=1e-12)
    assert out == [5.0] * 6   # saturated at the default 5 V limit


def test_filtered_pd_step_response_hand_computed_and_dc_gain_kp():
    kp, kd = 20.0, 1.0
    pd = DiscretePD(kp, kd, form='filtered-pd', voltage_limit=1e6)
    got = [pd.update(1.0, 0.0) for _ in range(400)]
    h0 = 1 - (TAU / DT) * (1 - A_POLE)          # filtered error after a ramp over one sample
    assert h0 == pytest.approx(0.17580011509, rel=1e-9)
    assert got[0] == pytest.approx(kp * h0 + kd * 164.8399769821804, rel=1e-12)
    h3 = 1 - (1 - h0) * A_POLE ** 3
    assert got[3] == pytest.approx(kp * h3 + kd * 164.8399769821804 * A_POLE ** 3, rel=1e-12)
    assert got[-1] == pytest.approx(kp, rel=1e-12)


@pytest.mark.parametrize('form', PD_FORMS)
def test_sinusoid_response_matches_the_continuous_law_at_low_frequency(form):
    kp, kd = 20.0, 1.0
    f = 5.0
    w = 2 * math.pi * f
    s = 1j * w
    C = kp + kd * s / (TAU * s + 1) if form == 'filtered-derivative' else (kp + kd * s) / (TAU * s + 1)
    pd = DiscretePD(kp, kd, form=form, voltage_limit=1e6)
    k = np.arange(2000)
    t = k * DT
    e = np.sin(w * t)
    u = np.array([pd.update(ek, 0.0) for ek in e])
    # the continuous steady state, after the start transient (decays as a^k) has gone
    ref = abs(C) * np.sin(w * t + cmath.phase(C))
    tail = slice(1000, None)
    err = np.max(np.abs(u[tail] - ref[tail])) / abs(C)
    # interpolation error ~ (omega dt)^2 = 3.9e-3 scale; a half-sample delay (backward Euler,
    # rectangle rules) would be off by omega dt / 2 on the derivative part, ~2.6e-2 here
    assert err < 2.5e-3


def test_derivative_on_measurement_has_no_setpoint_kick():
    kp, kd = 20.0, 1.0
    pd = DiscretePD(kp, kd, derivative_on='measurement', voltage_limit=1e6)
    got = [pd.update(0.1, 0.0) for _ in range(5)]
    assert got == pytest.approx([kp * 0.1] * 5, rel=1e-15)
    kick = DiscretePD(kp, kd, voltage_limit=1e6).update(0.1, 0.0)
    assert kick == pytest.approx(kp * 0.1 + kd * 164.8399769821804 * 0.1)


@pytest.mark.parametrize('form', PD_FORMS)
def test_derivative_on_measurement_gives_the_same_loop_law_at_constant_setpoint(form):
    a = DiscretePD(15.0, 0.8, form=form, derivative_on='error', voltage_limit=1e6)
    b = DiscretePD(15.0, 0.8, form=form, derivative_on='measurement', voltage_limit=1e6)
    y = 0.01 * np.sin(np.arange(300) * 0.05) ** 2
    ua = [a.update(0.0, yk) for yk in y]
    ub = [b.update(0.0, yk) for yk in y]
    assert ua == pytest.approx(ub, rel=1e-12, abs=1e-15)


def test_saturation_clamps_and_keeps_the_unsaturated_value():
    pd = DiscretePD(100.0, 0.0, voltage_limit=5.0)
    assert pd.update(1.0, 0.0) == 5.0
    assert pd.last_unsaturated == pytest.approx(100.0)
    assert pd.update(-1.0, 0.0) == -5.0
    assert pd.update(0.01, 0.0) == pytest.approx(1.0)   # no memory of the saturated samples


def test_set_gains_is_bumpless_then_converges_to_the_new_law():
    y = 1e-5 * np.arange(400)   # a slowly moving cart
    pd = DiscretePD(20.0, 1.0, voltage_limit=1e6)
    new = DiscretePD(40.0, 2.0, voltage_limit=1e6)   # the new law from the start: same filter states
    out = []
    for k, yk in enumerate(y):
        if k == 200:
            before = pd.last_unsaturated
            pd.set_gains(kp=40.0, kd=2.0)
        out.append(pd.update(0.05, yk))
        ref = new.update(0.05, yk)
        if k == 200:
            # continuous: the jump is that of one sample of the new law, not the gain change
            assert abs(ref - before) > 0.5
            assert abs(out[-1] - before) < 0.02 * abs(ref - before)
    assert out[-1] == pytest.approx(ref, abs=1e-9)


def test_set_gains_without_bumpless_switches_at_once():
    pd = DiscretePD(20.0, 1.0, voltage_limit=1e6)
    new = DiscretePD(30.0, 1.0, voltage_limit=1e6)
    for yk in [0.0, 0.001, 0.002]:
        pd.update(0.05, yk)
        new.update(0.05, yk)
    pd.set_gains(kp=30.0, bumpless=False)
    assert pd.update(0.05, 0.003) == pytest.approx(new.update(0.05, 0.003), rel=1e-14)


def test_reset_returns_to_rest():
    pd = DiscretePD(20.0, 1.0)
    first = pd.update(0.01, 0.0)
    pd.update(0.01, 0.002)
    pd.reset()
    assert pd.update(0.01, 0.0) == first


@pytest.mark.parametrize('kwargs', [dict(kp=float('nan'), kd=1.0), dict(kp=1.0, kd=1.0, tau=0.0),
                                    dict(kp=1.0, kd=1.0, form='pid'), dict(kp=1.0, kd=1.0, derivative_on='x')])
def test_bad_arguments_are_rejected(kwargs):
    with pytest.raises(ValueError):
        DiscretePD(**kwargs)


def test_nan_measurement_is_rejected():
    with pytest.raises(ValueError):
        DiscretePD(1.0, 1.0).update(0.1, float('nan'))


def test_rate_limited_reference_ramps_at_the_limit():
    sh = SetpointShaper(rate_limit=0.05, dt=DT)
    got = [sh.update(0.1) for _ in range(1100)]
    assert got[0] == pytest.approx(1e-4)
    assert got[499] == pytest.approx(0.05)
    assert got[999] == pytest.approx(0.1) and got[-1] == 0.1


def test_prefilter_step_is_exact_first_order_at_the_samples():
    sh = SetpointShaper(prefilter_tau=0.2, dt=DT)
    got = np.array([sh.update(0.1) for _ in range(500)])
    t = (np.arange(500) + 1) * DT
    assert got == pytest.approx(0.1 * (1 - np.exp(-t / 0.2)), rel=1e-12)


def test_shaper_without_options_passes_the_setpoint():
    sh = SetpointShaper()
    assert not sh.active and sh.update(0.3) == 0.3
