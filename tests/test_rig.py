"""The discrete rig: exact ZOH, D/A and encoder quantization, end stops.

Expectations come from independent computations: an adaptive stiff ODE solver (solve_ivp,
Radau) on hand-written equations of motion, hand-derived steady states, and the Q4's numbers.
"""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flexcart_core.params import load_params
from flexcart_core import quantizers
from flexcart_core import rig as rigmod
from flexcart_core.quantizers import counts_to_position, dac_code, dac_output, position_to_counts
from flexcart_core.rig import Rig
from flexcart_core.simulate import simulate_rig

# Appendix A values, copied (tests do not read ../shared).
M1, M2 = 0.96, 0.47
RG, NG, KT, KB = 0.00635, 3.71, 0.00767, 0.00767
RA, LA, BM, JM = 2.6, 180e-6, 0.000018, 3.9e-7
KF, BF, B1, B2 = 142.0, 2.2, 0.002, 0.002
STOP = 0.814 / 2
RES = 2.275e-5


@pytest.fixture(scope='module')
def params():
    return load_params()


def chain_rhs(V, held0=False):
    """Hand-written equations of motion of the 2-cart rig (seed's equations, fc eliminated)."""
    r = NG / RG
    m0 = M1 + JM * r * r
    b0 = B1 + BM * r * r

    def f(t, s):
        x1, x2, v1, v2, i = s
        spring = KF * (x1 - x2) + BF * (v1 - v2)
        if held0:
            a1 = 0.0
            v1 = 0.0
        else:
            a1 = (KT * r * i - b0 * v1 - spring) / m0
        a2 = (spring - B2 * v2) / M2 if not held0 else (KF * (x1 - x2) + BF * (0.0 - v2) - B2 * v2) / M2
        di = (V - RA * i - NG * KB / RG * v1) / LA
        return [0.0 if held0 else v1, v2, a1, a2, di]
    return f, m0, b0, r


def test_held_voltage_over_many_steps_matches_stiff_ode_solution(params):
    rig = Rig(params, dt=0.001)
    V = 1.25   # 256 D/A steps: exactly representable, so the rig applies exactly V
    for _ in range(300):
        rig.step(V)
    f, *_ = chain_rhs(V)
    ref = solve_ivp(f, (0.0, 0.3), [0, 0, 0, 0, 0], method='Radau', rtol=1e-11, atol=1e-14)
    s = rig.state()
    got = np.r_[s.position, s.velocity, s.current]
    assert np.allclose(got, ref.y[:, -1], rtol=1e-7, atol=1e-11)


def test_explicit_euler_at_1khz_would_blow_up_so_exactness_matters(params):
    # The armature pole -Ra/La ~ -14,444 rad/s: |1 + lambda dt| > 1 at dt = 1 ms.
    A, _ = rigmod.plant_matrices(params)
    lam = np.linalg.eigvals(A)
    assert np.max(np.abs(1 + lam * 0.001)) > 10
    rig = Rig(params, dt=0.001)
    for _ in range(1000):
        rig.step(0.2)
    assert np.all(np.isfinite(rig.state().position))


def test_constant_voltage_reaches_hand_derived_terminal_velocity(params):
    # At steady state both carts move together: Kt r i = (B1 + B2 + Bm r^2) v and V = Ra i + Kb r v.
    _, _, b0, r = chain_rhs(0.0)
    V = 0.625   # 128 D/A steps, exact
    v_ss = V * KT * r / (RA * (b0 + B2) + KT * KB * r * r)
    assert v_ss == pytest.approx(0.0777, abs=5e-4)   # ~7.8 cm/s at 0.625 V
    rig = Rig(params, dt=0.001)
    for _ in range(3500):   # the spring mode decays at ~3.3 1/s; 23 cm travelled, inside the stops
        rig.step(V)
    s = rig.state()
    assert s.velocity == pytest.approx([v_ss, v_ss], rel=1e-4)
    assert s.current == pytest.approx((V - KB * r * v_ss) / RA, rel=1e-4)
    assert s.power == pytest.approx(s.voltage * s.current)


def test_dac_quantizes_to_the_12_bit_code_grid_over_10_volts(params):
    lsb = 20.0 / 4096
    assert quantizers.dac_lsb(params) == lsb
    assert dac_code(5.0, params) == 1024 and dac_output(5.0, params) == 5.0
    assert dac_output(0.0024, params) == 0.0                 # below half an LSB
    assert dac_output(0.0025, params) == lsb
    assert dac_output(1.0, params) == round(1.0 / lsb) * lsb == 205 * lsb
    assert dac_code(10.0, params) == 2047                    # top of the code range
    assert dac_code(-10.5, params) == -2048
    # Amplifier supply limit after the D/A: 6 V asks for code 1229 but the motor sees 5 V.
    assert dac_code(6.0, params) == 1229 and dac_output(6.0, params) == 5.0
    assert dac_output(-7.0, params) == -5.0


def test_a_command_is_in_motor_volts_whatever_the_amplifier_gain(params):
    """A command is the voltage asked for at the motor (G1's input, the PD's output): the D/A is
    written v / gain. A +-5 V D/A behind a gain-2 amplifier has the same steps at the motor
    (10/4096 V x 2) as the shipped +-10 V D/A at gain 1, so the two rigs are the same rig. The
    gain used to multiply the command instead: the loop gain doubled, and a 5 V command was
    beyond the +-5 V D/A (the plant refused every saturated PD command)."""
    gain2 = params.replace(dac_range=5.0, amplifier_gain=2.0)
    assert dac_code(1.234, gain2) == dac_code(1.234, params) == 253
    assert dac_output(1.234, gain2) == 253 * 20.0 / 4096
    assert dac_output(5.0, gain2) == 5.0 and dac_code(5.0, gain2) == 1024
    assert gain2.command_range == 10.0
    shipped = simulate_rig(params, 40.0, 1.8, setpoint=0.05, duration=1.0)
    other = simulate_rig(gain2, 40.0, 1.8, setpoint=0.05, duration=1.0)
    assert np.max(np.abs(shipped.voltage)) == 5.0                     # saturated: the range matters
    assert np.array_equal(shipped.position, other.position) and np.array_equal(shipped.counts, other.counts)
    assert np.array_equal(shipped.voltage, other.voltage) and np.array_equal(shipped.dac_code, other.dac_code)
    # Without the D/A's steps the motor gets the command itself, not gain x command.
    rig = Rig(gain2, dac_quantization=False)
    rig.step(1.234)
    assert rig.state().voltage == 1.234


def test_rig_applies_the_quantized_voltage(params):
    rig = Rig(params)
    rig.step(1.234)
    s = rig.state()
    assert s.commanded_voltage == 1.234
    assert s.voltage == 253 * 20.0 / 4096 and s.dac_code == 253


def test_encoder_counts_nearest_count_from_the_start_position(params):
    assert position_to_counts([0.4 * RES, 0.6 * RES, -0.4 * RES, -0.6 * RES, 100 * RES], params).tolist() == \
        [0, 1, 0, -1, 100]
    # 24-bit signed wrap
    assert quantizers.wrap_counts([2 ** 23, 2 ** 23 - 1, -2 ** 23 - 1], 24).tolist() == [-2 ** 23, 2 ** 23 - 1, 2 ** 23 - 1]
    rig = Rig(params, initial_position=[0.1, 0.12])
    assert rig.encoder_counts().tolist() == [0, 0]          # Q4 zeroed at start-up
    for _ in range(400):
        rig.step(0.3)
    s = rig.state()
    expect = np.floor((s.position - np.array([0.1, 0.12])) / RES + 0.5).astype(int)
    assert rig.encoder_counts().tolist() == expect.tolist()
    assert abs(expect[-1]) > 100
    assert counts_to_position(rig.encoder_counts()[-1], params) == pytest.approx(s.position[-1] - 0.12, abs=RES / 2)


def test_encoder_noise_is_seeded_and_has_the_requested_spread(params):
    a = Rig(params, encoder_noise=2.0, rng_seed=7)
    b = Rig(params, encoder_noise=2.0, rng_seed=7)
    ca, cb = [], []
    for _ in range(4000):
        a.step(0.0)
        b.step(0.0)
        ca.append(a.encoder_counts())
        cb.append(b.encoder_counts())
    ca = np.array(ca)
    assert np.array_equal(ca, np.array(cb))
    # floor(0.5 + N(0, 2^2)): std sqrt(4 + 1/12) (rounding adds a uniform quantization error)
    assert ca.std() == pytest.approx(math.sqrt(4 + 1 / 12), rel=0.05)
    assert abs(ca.mean()) < 0.1


def test_end_stop_holds_both_carts_and_stalls_the_motor(params):
    rig = Rig(params)
    peak = 0.0
    for _ in range(3000):
        rig.step(5.0)
        peak = max(peak, np.max(np.abs(rig.state().position)))
    s = rig.state()
    assert peak <= STOP
    assert s.position.tolist() == [STOP, STOP]
    assert s.velocity.tolist() == [0.0, 0.0]
    assert s.at_end_stop.tolist() == [True, True]
    # Shaft stopped: no back-EMF, the stall current V/Ra flows.
    assert s.current == pytest.approx(5.0 / RA, rel=1e-9)
    # Reverse: the force pulls away from the stop, the carts leave it.
    for _ in range(200):
        rig.step(-5.0)
    s = rig.state()
    assert s.at_end_stop.tolist() == [False, False]
    assert np.all(s.position < STOP - 0.01)


def test_carts_never_pass_the_stops_under_bang_bang_drive(params):
    rig = Rig(params)
    worst = 0.0
    for k in range(6000):
        rig.step(5.0 if (k // 1500) % 2 == 0 else -5.0)
        worst = max(worst, np.max(np.abs(rig.state().position)))
    assert worst <= STOP
    assert worst == STOP   # it did reach them


def test_stop_hit_inside_a_step_is_located_exactly(params):
    # Start 5 mm from the + stop at rest with 3 V; compare with an event-driven ODE reference:
    # free motion until cart 0 reaches the stop, then cart 0 pinned (v0 = 0) with the shaft stopped.
    V, x0 = 3.125, STOP - 0.005   # 640 D/A steps, exact
    f_free, *_ = chain_rhs(V)
    hit = lambda t, s: s[0] - STOP
    hit.terminal, hit.direction = True, 1
    free = solve_ivp(f_free, (0, 1.0), [x0, x0, 0, 0, 0], method='Radau', rtol=1e-11, atol=1e-14, events=hit)
    t_hit = free.t_events[0][0]
    s_hit = free.y_events[0][0].copy()
    assert 0.01 < t_hit < 0.2 and not float(t_hit / 0.001).is_integer()
    s_hit[0], s_hit[2] = STOP, 0.0
    f_held, *_ = chain_rhs(V, held0=True)
    n_steps = int(math.ceil(t_hit / 0.001)) + 40
    t_end = n_steps * 0.001
    held = solve_ivp(f_held, (t_hit, t_end), s_hit, method='Radau', rtol=1e-11, atol=1e-14, dense_output=True)
    # The reference is only valid if cart 0 stays pushed into the stop and cart 1 stays off it.
    ts = np.linspace(t_hit, t_end, 400)
    ys = held.sol(ts)
    r = NG / RG
    push = KT * r * ys[4] - KF * (STOP - ys[1]) - BF * (0 - ys[3])
    assert np.all(push > 0) and np.all(ys[1] < STOP)
    rig = Rig(params, dt=0.001, initial_position=x0)
    for _ in range(n_steps):
        rig.step(V)
    s = rig.state()
    assert s.at_end_stop.tolist() == [True, False]
    assert s.position[0] == STOP and s.velocity[0] == 0.0
    assert s.position[1] == pytest.approx(held.y[1, -1], abs=1e-9)
    assert s.velocity[1] == pytest.approx(held.y[3, -1], abs=1e-7)
    assert s.current == pytest.approx(held.y[4, -1], rel=1e-7)


def test_step_discretization_is_computed_once_per_configuration(params):
    rigmod._step_matrices.cache_clear()
    rig = Rig(params, dt=0.001)
    for _ in range(500):
        rig.step(0.1)
    assert rigmod._step_matrices.cache_info().misses == 1


@pytest.mark.parametrize('bad', [float('nan'), float('inf'), -float('inf')])
def test_non_finite_command_is_rejected_and_state_untouched(params, bad):
    rig = Rig(params)
    rig.step(1.0)
    before = rig.state()
    with pytest.raises(ValueError):
        rig.step(bad)
    after = rig.state()
    assert after.sample == before.sample == 1
    assert np.array_equal(after.position, before.position)


def test_initial_position_outside_the_travel_is_rejected(params):
    with pytest.raises(ValueError):
        Rig(params, initial_position=0.5)
    with pytest.raises(ValueError):
        Rig(params, initial_position=[0.0, 0.0, 0.0])


def test_three_cart_chain_runs_and_respects_stops():
    from flexcart_core.params import with_n_carts
    p3 = with_n_carts(load_params(), 3)
    rig = Rig(p3, initial_position=[0.3, 0.3, 0.3])
    for _ in range(2000):
        rig.step(5.0)
    s = rig.state()
    assert s.position.tolist() == [STOP] * 3
    assert rig.encoder_counts().shape == (3,)


def test_release_inside_a_step_is_located_exactly(params):
    # Cart 0 pinned at the + stop by 3.125 V, then the voltage reverses: the armature current
    # (time constant La/Ra = 69 us) reverses the force within the first step, so the release
    # falls inside it. Reference: pinned ODE until the push on the stop reaches 0, then free ODE.
    V, x0 = 3.125, STOP - 0.005
    rig = Rig(params, dt=0.001, initial_position=x0)
    for _ in range(60):
        rig.step(V)
    s0 = rig.state()
    assert s0.at_end_stop.tolist() == [True, False]
    r = NG / RG
    f_held, *_ = chain_rhs(-V, held0=True)
    f_free, *_ = chain_rhs(-V)

    def push(t, s):
        return KT * r * s[4] - KF * (s[0] - s[1]) - BF * (0 - s[3])
    push.terminal, push.direction = True, -1
    start = np.r_[s0.position, s0.velocity, s0.current]
    held = solve_ivp(f_held, (0, 0.001), start, method='Radau', rtol=1e-12, atol=1e-15, events=push)
    t_rel = held.t_events[0][0]
    assert 0 < t_rel < 0.001                       # inside the first step
    free = solve_ivp(f_free, (t_rel, 0.005), held.y_events[0][0], method='Radau', rtol=1e-12, atol=1e-15)
    for _ in range(5):
        rig.step(-V)
    s = rig.state()
    assert s.at_end_stop.tolist() == [False, False]
    assert s.position == pytest.approx(free.y[:2, -1], abs=1e-10)
    assert s.velocity == pytest.approx(free.y[2:4, -1], abs=1e-8)
    assert s.current == pytest.approx(free.y[4, -1], rel=1e-7)
    # Released at the step boundary instead (no root finding), cart 0 would lag measurably.
    held_to_boundary = solve_ivp(f_held, (0, 0.001), start, method='Radau', rtol=1e-12, atol=1e-15)
    late = solve_ivp(f_free, (0.001, 0.005), held_to_boundary.y[:, -1], method='Radau', rtol=1e-12, atol=1e-15)
    assert abs(late.y[0, -1] - free.y[0, -1]) > 100 * 1e-10


def test_plain_state_values_and_counts_are_the_state_and_encoders_of_each_sample(params):
    # The plant node packs its messages from Rig.state_values() and Rig.counts (plain Python
    # values, no arrays); they must be the same numbers, of the same types a message takes,
    # as state() and encoder_counts(), also while a cart is held at a stop.
    rig = Rig(params, dt=0.001, initial_position=0.3)
    held_seen = released = False
    for k in range(900):
        rig.step(5.0 if k < 600 else -0.5)
        s, v = rig.state(), rig.state_values()
        assert v.position == s.position.tolist() and v.velocity == s.velocity.tolist()
        assert (v.current, v.voltage, v.power, v.commanded_voltage) == (
            s.current, s.voltage, s.power, s.commanded_voltage)
        assert v.at_end_stop == s.at_end_stop.tolist()
        assert all(type(x) is float for x in v.position + v.velocity + [v.current, v.voltage, v.power])
        assert all(type(b) is bool for b in v.at_end_stop)
        assert list(rig.counts) == rig.encoder_counts().tolist()
        assert all(type(c) is int for c in rig.counts)
        # Counts from the position, by hand: floor(d / res + 1/2), zero at the start position.
        assert list(rig.counts) == [math.floor((x - 0.3) / RES + 0.5) for x in v.position]
        held_seen |= all(v.at_end_stop)
        released |= held_seen and not any(v.at_end_stop)
    assert held_seen and released   # both carts reached the stop (5 V from 0.3 m) and left it (-0.5 V)
