"""Q5, longer chains (flexcart_core.chain): structure of G1 for N carts, the gain-plane regions,
and how close the PD comes to the spec. Expectations are derived here by hand or computed with
independent code (own state-space assembly, own Routh array, dense step simulation)."""
import math

import numpy as np
import pytest
from scipy import signal

from flexcart_core.params import load_params
from flexcart_core import chain

# Appendix A values (copied; tests never read the seed). Extra carts repeat the passive cart.
M1, M2, RG, NG, KT, KB, RA, LA = 0.96, 0.47, 0.00635, 3.71, 0.00767, 0.00767, 2.6, 180e-6
KF, BF, B1, B2, BM, JM = 142.0, 2.2, 0.002, 0.002, 0.000018, 3.90e-7
TAU = 0.005
F = NG * KT / RG          # N per A on cart 0
KE = NG * KB / RG         # V per m/s of cart 0
M0 = M1 + JM * (NG / RG) ** 2     # cart 0 with the reflected rotor
B0 = B1 + BM * (NG / RG) ** 2


def independent_matrices(n):
    """x' = A x + B va for n carts, written out equation by equation (not model.plant_matrices)."""
    masses = [M0] + [M2] * (n - 1)
    friction = [B0] + [B2] * (n - 1)
    size = 2 * n + 1
    A = np.zeros((size, size))
    for k in range(n):
        A[k, n + k] = 1.0                                   # x_k' = v_k
        A[n + k, n + k] -= friction[k] / masses[k]
        for j in (k - 1, k + 1):                            # spring-damper to each neighbour
            if 0 <= j < n:
                A[n + k, k] -= KF / masses[k]
                A[n + k, j] += KF / masses[k]
                A[n + k, n + k] -= BF / masses[k]
                A[n + k, n + j] += BF / masses[k]
    A[n, 2 * n] = F / M0                                    # motor force on cart 0
    A[2 * n, n] = -KE / LA                                  # back-EMF
    A[2 * n, 2 * n] = -RA / LA
    B = np.zeros((size, 1))
    B[2 * n, 0] = 1.0 / LA
    return A, B


def independent_g1(n):
    """Monic (num, den) of X_{n-1}/Va: den from the eigenvalues of the independent A; num by hand:
    the force reaches the last cart through the n-1 couplings, F prod (Bf s + Kf), over the
    leading coefficient La M0 M2^(n-1) of the unnormalized denominator."""
    A, _ = independent_matrices(n)
    eig = np.linalg.eigvals(A)
    # A has the exact eigenvalue 0 (no spring to ground, rows of K sum to 0): keep it exact.
    rest = np.delete(eig, np.argmin(np.abs(eig)))
    den = np.polymul(np.real(np.poly(rest)), [1.0, 0.0])
    num = F * np.array([1.0])
    for _ in range(n - 1):
        num = np.polymul(num, [BF, KF])
    return num / (LA * M0 * M2 ** (n - 1)), den


def routh_stable(char):
    """Strict Hurwitz test of a real polynomial by its Routh array (first column all > 0)."""
    c = [float(x) for x in char]
    if c[0] < 0:
        c = [-x for x in c]
    rows = [c[0::2], c[1::2]]
    width = len(rows[0])
    rows = [r + [0.0] * (width - len(r)) for r in rows]
    for _ in range(len(c) - 2):
        a, b = rows[-2], rows[-1]
        if b[0] == 0.0:
            return False
        rows.append([(b[0] * a[i + 1] - a[0] * b[i + 1]) / b[0] for i in range(width - 1)] + [0.0])
    return all(r[0] > 0 for r in rows)


def closed_loop(num, den, kp, kd):
    cn = np.array([kp * TAU + kd, kp])
    return np.polymul(cn, num), np.polyadd(np.polymul([TAU, 1.0], den), np.polymul(cn, num))


def dense_step(num, den, kp, kd, t_end=40.0, dt=1e-3):
    """(settling time, overshoot %) of the unit step from a dense exact-ZOH simulation."""
    cnum, char = closed_loop(num, den, kp, kd)
    t = np.arange(0.0, t_end + dt / 2, dt)
    _, y = signal.step((cnum, char), T=t)
    outside = np.flatnonzero(np.abs(y - 1.0) > 0.02)
    if outside.size and outside[-1] == t.size - 1:
        ts = math.inf                                  # still outside the band at t_end
    else:
        ts = t[outside[-1] + 1] if outside.size else 0.0
    return ts, 100.0 * max(y.max() - 1.0, 0.0)


@pytest.fixture(scope='module')
def params():
    return load_params()


@pytest.fixture(scope='module')
def study(params):
    return chain.chain_study(params)   # N = 2, 3, 4 on the default 401 x 201 plane


@pytest.mark.parametrize('n', [1, 2, 3, 4, 5])
def test_g1_order_is_2n_plus_1_and_numerator_degree_n_minus_1(params, n):
    # States: N positions, N velocities, 1 current -> order 2N+1. The voltage reaches the last
    # cart through the N-1 couplings (Bf s + Kf) -> numerator degree N-1, relative degree N+2.
    c = chain.chain_case(params, n, np.array([10.0, 20.0]), np.array([0.0, 1.0]))
    assert (c.order, c.numerator_degree, c.relative_degree) == (2 * n + 1, n - 1, n + 2)


@pytest.mark.parametrize('n', [2, 3, 4])
def test_g1_matches_an_independent_state_space_assembly(study, n):
    c = study.case(n)
    A, B = independent_matrices(n)
    eig = np.linalg.eigvals(A)
    for p in c.poles:
        assert np.min(np.abs(eig - p)) <= 1e-7 * max(1.0, abs(p)), p
    # Frequency response X_{n-1}/Va = C (sI - A)^-1 B at a few frequencies (validates the numerator).
    Crow = np.zeros(2 * n + 1)
    Crow[n - 1] = 1.0
    for w in (0.3, 3.0, 12.0, 40.0, 500.0):
        s = 1j * w
        expected = Crow @ np.linalg.solve(s * np.eye(2 * n + 1) - A, B[:, 0])
        got = np.polyval(c.num, s) / np.polyval(c.den, s)
        assert abs(got - expected) <= 1e-8 * abs(expected), w


@pytest.mark.parametrize('n', [2, 3, 4])
def test_zeros_are_minus_kf_over_bf_once_per_coupling(study, n):
    c = study.case(n)
    assert c.zeros.size == n - 1
    assert np.all(c.zeros == -KF / BF)
    assert np.allclose(np.polyval(c.num, -KF / BF), 0.0, atol=1e-9 * abs(c.num[-1]))


def test_exactly_one_free_integrator_and_zero_sse_wherever_stable(study):
    for c in study.cases:
        assert c.integrators == 1 and c.den[-1] == 0.0 and c.num[-1] != 0.0
        # Final value theorem: e_ss = Cd(0) Gd(0) / (Cd(0) Gd(0) + Kp Gn(0)) = 0 for Gd(0) = 0.
        assert c.sse_max_abs == 0.0
        assert np.all(c.scan.sse[c.scan.stable] == 0.0)


@pytest.mark.parametrize('n', [2, 3, 4])
def test_best_pair_meets_the_spec_and_settles_at_the_reference_in_a_dense_simulation(study, n):
    c = study.case(n)
    kp, kd, ts, os_ = c.best
    num, den = independent_g1(n)
    ts_sim, os_sim = dense_step(num, den, kp, kd, t_end=20.0)
    assert ts_sim < 5.0 and os_sim < 10.0
    assert ts == pytest.approx(ts_sim, abs=2e-3)
    assert os_ == pytest.approx(os_sim, abs=1e-2)
    # No steady-state error: the simulated response ends at the reference.
    cnum, char = closed_loop(num, den, kp, kd)
    _, y = signal.step((cnum, char), T=np.linspace(0.0, 30.0, 3001))
    assert abs(y[-1] - 1.0) < 1e-6


def test_armature_pole_stays_near_minus_ra_over_la(study):
    poles = [c.armature_pole for c in study.cases]
    for p in poles:
        assert p.imag == 0.0
        assert abs(p.real + RA / LA) < 1e-3 * RA / LA
    assert max(p.real for p in poles) - min(p.real for p in poles) < 1e-9 * RA / LA


@pytest.mark.parametrize('n', [2, 3, 4])
def test_terminal_speed_per_volt_from_the_force_balance(study, n):
    # Steady motion: springs relaxed, all carts at speed v; F i = (B0 + (n-1) B2) v, Ra i + Ke v = V.
    expected = F / (RA * (B0 + (n - 1) * B2) + KE * F)
    assert study.case(n).g2_dc_gain == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize('n', [2, 3, 4])
def test_p_only_gain_limit_is_where_the_phase_crosses_minus_180(study, n):
    c = study.case(n)
    num, den = independent_g1(n)
    g = np.polyval(num, 1j * c.w180) / np.polyval(den, 1j * c.w180)
    assert abs(abs(np.angle(g)) - math.pi) < 1e-7
    assert c.p_gain_limit == pytest.approx(1.0 / abs(g), rel=1e-7)
    for factor, stable in ((0.98, True), (1.02, False)):
        _, char = closed_loop(num, den, factor * c.p_gain_limit, 0.0)
        assert routh_stable(char) is stable
        assert bool(np.all(np.roots(char).real < 0)) is stable


def test_stable_regions_match_routh_hurwitz_and_shrink_nested(params):
    kp = np.linspace(-200, 200, 21)
    kd = np.linspace(-10, 10, 11)
    s = chain.chain_study(params, (2, 3, 4), kp, kd)
    masks = {}
    for n in (2, 3, 4):
        num, den = independent_g1(n)
        masks[n] = np.array([[routh_stable(closed_loop(num, den, a, b)[1]) for b in kd] for a in kp])
        assert s.case(n).stable_count == int(masks[n].sum())
        assert np.array_equal(s.case(n).scan.stable, masks[n])
    # On this grid (checked independently above): each longer chain's stable set lies inside the
    # shorter one's and is strictly smaller.
    assert np.all(masks[3] <= masks[2]) and np.all(masks[4] <= masks[3])
    assert masks[2].sum() > masks[3].sum() > masks[4].sum() > 0
    assert s.nested_stable == [(2, 3, True), (3, 4, True)]


def test_closest_approach_quantifies_the_miss_when_nothing_is_feasible(params):
    kp = np.array([26.0, 30.0, 34.0, 38.0])
    kd = np.array([-2.0, 0.0, 2.0])
    c = chain.chain_case(params, 4, kp, kd)
    num, den = independent_g1(4)
    ts = np.zeros((kp.size, kd.size))
    os_ = np.zeros_like(ts)
    for i, a in enumerate(kp):
        for j, b in enumerate(kd):
            assert routh_stable(closed_loop(num, den, a, b)[1])
            ts[i, j], os_[i, j] = dense_step(num, den, a, b, t_end=40.0)
    feasible = (ts < 5.0) & (os_ < 10.0)
    assert not feasible.any() and c.feasible_count == 0 and c.best is None
    # No stable point overshoots less than 10 %: no settling time to quote under that constraint.
    assert np.all(os_ >= 10.0) and c.approach['min_settling_time'] is None and c.approach['settling_time_miss'] is None
    quick = np.where(ts < 5.0, os_, np.inf)
    i, j = np.unravel_index(np.argmin(quick), quick.shape)
    got = c.approach['min_overshoot']
    assert (got['kp'], got['kd']) == (kp[i], kd[j])
    assert got['value'] == pytest.approx(quick[i, j], abs=1e-2)
    assert c.approach['overshoot_miss'] == pytest.approx(quick[i, j] - 10.0, abs=1e-2)
    ratio = np.maximum(ts / 5.0, os_ / 10.0)
    assert c.approach['min_spec_ratio']['value'] == pytest.approx(ratio.min(), abs=1e-3)
    assert c.approach['min_spec_ratio']['value'] > 1.0


def test_two_cart_gains_do_not_carry_over_to_longer_chains(study):
    kp, kd = study.reference_gains
    assert (kp, kd) == study.case(2).best[:2]
    results = {r['n_carts']: r for r in study.reference_results}
    assert results[2]['feasible']
    for n in (3, 4):
        num, den = independent_g1(n)
        ts, os_ = dense_step(num, den, kp, kd, t_end=60.0)
        assert results[n]['feasible'] is False and (ts >= 5.0 or os_ >= 10.0)
        assert results[n]['overshoot'] == pytest.approx(os_, abs=1e-2)


def test_a_pair_feasible_for_every_chain_length_exists_and_is_counted(study):
    common = np.logical_and.reduce([c.scan.feasible for c in study.cases])
    assert study.common_feasible_count == int(common.sum()) > 0
    # Spot-check one common pair by dense simulation on all three chains.
    i, j = np.argwhere(common)[len(np.argwhere(common)) // 2]
    kp, kd = study.cases[0].scan.kp_values[i], study.cases[0].scan.kd_values[j]
    for n in (2, 3, 4):
        ts, os_ = dense_step(*independent_g1(n), kp, kd, t_end=20.0)
        assert ts < 5.0 and os_ < 10.0, (n, kp, kd)


def test_chain_lengths_are_sorted_and_deduplicated(params):
    s = chain.chain_study(params, (4, 2, 2), np.array([10.0, 20.0]), np.array([0.0]))
    assert [c.n_carts for c in s.cases] == [2, 4]
