"""The N-cart model against independent expectations: the seed's printed G1, hand-derived
closed forms (1 and 2 carts), a Lagrangian assembly written here from energies (3 and 4 carts)
and the sympy derivation."""
import numpy as np
import pytest
import sympy as sp

from flexcart_core import model, symbolic
from flexcart_core.params import load_params, with_n_carts

# Appendix A values, copied (tests must not read the shared seed).
M1, M2, RG, NG, KT, KB, RA, LA = 0.96, 0.47, 0.00635, 3.71, 0.00767, 0.00767, 2.6, 180e-6
KF, BF, B1, B2, BM, JM = 142.0, 2.2, 0.002, 0.002, 0.000018, 3.90e-7
SEED_NUM = [106604.95, 6880865.21]
SEED_DEN = [1.0, 14456.76, 280415.99, 7100018.02, 55372388.44, 0.0]


@pytest.fixture(scope='module')
def rig():
    return load_params()


def one_cart(params):
    return params.replace(masses=[M1], cart_friction=[B1], spring_stiffness=[], spring_damping=[])


def rel(a, b):
    return np.abs(np.asarray(a, float) - np.asarray(b, float)) / np.abs(np.asarray(b, float))


# --- the seed ------------------------------------------------------------------------------

def test_derived_numerator_matches_seed_to_1e_6(rig):
    num, _ = model.g1_coefficients(rig)
    assert len(num) == 2
    assert np.all(rel(num, SEED_NUM) < 1e-6)


def test_derived_denominator_is_within_documented_3e_4_of_seed(rig):
    _, den = model.g1_coefficients(rig)
    assert len(den) == 6 and den[0] == 1.0 and den[-1] == 0.0
    errors = rel(den[1:-1], SEED_DEN[1:-1])
    assert np.all(errors < 3e-4)
    # ... and really differs (the physical model keeps B2, the seed does not): a3 is off by 2.2e-4.
    assert errors[1] == pytest.approx(2.193e-4, rel=1e-3)


def test_seed_interpretation_b2_omitted_reproduces_every_printed_digit(rig):
    num, den = model.g1_coefficients(rig, interpretation='seed')
    # Within half a unit of the seed's last printed (second) decimal, coefficient by coefficient.
    assert np.all(np.abs(num - SEED_NUM) <= 0.005)
    assert np.all(np.abs(den - SEED_DEN) <= 0.005)
    assert model.interpreted_params(rig, 'seed').cart_friction == (B1, 0.0)


def test_seed_comparison_reports_per_coefficient_errors(rig):
    cmp = model.seed_comparison(rig)
    assert set(cmp['coefficients']) == {'b1', 'b0', 'a4', 'a3', 'a2', 'a1'}
    # a3 (s^3): 280477.48 derived vs 280415.99 printed.
    assert cmp['coefficients']['a3']['rel_error'] == pytest.approx((280477.484 - 280415.99) / 280415.99, rel=1e-4)
    assert cmp['max_rel_error'] == pytest.approx(2.193e-4, rel=1e-3)
    assert not cmp['within_print_precision']
    seed = model.seed_comparison(rig, 'seed')
    assert seed['within_print_precision'] and seed['max_rel_error'] < 1e-7


def test_interpretation_table_ranks_seed_reading_first(rig):
    table = model.seed_interpretation_table(rig)
    assert table[0]['interpretation'] == 'seed'
    assert [r['interpretation'] for r in table if r['within_print_precision']] == ['seed']
    assert {r['interpretation'] for r in table} == set(model.SEED_INTERPRETATIONS)


def test_unknown_interpretation_is_a_params_error(rig):
    from flexcart_core.params import ParamsError
    with pytest.raises(ParamsError, match='interpretation'):
        model.g1_coefficients(rig, interpretation='nonsense')


# --- closed forms --------------------------------------------------------------------------

def test_one_cart_reduces_to_cart_on_motor_closed_form(rig):
    # X/Va = (N Kt/rg) / (s [ (La s + Ra)((M + Jm N^2/rg^2) s + B + Bm N^2/rg^2) + N^2 Kt Kb/rg^2 ])
    r2 = (NG / RG) ** 2
    me, be = M1 + JM * r2, B1 + BM * r2
    num = [NG * KT / RG]
    den = [LA * me, LA * be + RA * me, RA * be + KT * KB * r2, 0.0]
    num, den = np.array(num) / den[0], np.array(den) / den[0]
    n_model, d_model = model.g1_coefficients(one_cart(rig))
    assert np.allclose(n_model, num, rtol=1e-12, atol=0)
    assert np.allclose(d_model, den, rtol=1e-12, atol=0)


def test_two_carts_reproduce_hand_derived_rig_coefficients(rig):
    # Hand elimination: Me = M1 + Jm N^2/rg^2, Be = B1 + Bm N^2/rg^2, F = N Kt/rg, Ke = N Kb/rg,
    # mechanical det / s = Me M2 s^3 + c2 s^2 + c1 s + Kf (Be + B2).
    r2 = (NG / RG) ** 2
    me, be, f, ke = M1 + JM * r2, B1 + BM * r2, NG * KT / RG, NG * KB / RG
    c2 = me * (B2 + BF) + M2 * (be + BF)
    c1 = (me + M2) * KF + (be + BF) * (B2 + BF) - BF ** 2
    c0 = KF * (be + B2)
    den = np.array([LA * me * M2, LA * c2 + RA * me * M2, LA * c1 + RA * c2 + ke * f * M2,
                    LA * c0 + RA * c1 + ke * f * (B2 + BF), RA * c0 + ke * f * KF, 0.0])
    num = f * np.array([BF, KF])
    n_model, d_model = model.g1_coefficients(rig)
    assert np.allclose(n_model, num / den[0], rtol=1e-12, atol=0)
    assert np.allclose(d_model, den / den[0], rtol=1e-12, atol=0)


def test_g2_is_s_times_g1_with_integrator_cancelled(rig):
    n1, d1 = model.g1_coefficients(rig)
    n2, d2 = model.g2_coefficients(rig)
    assert np.array_equal(n1, n2) and np.array_equal(d1[:-1], d2)
    for s in (0.3j, 2.0 + 5j, -1.0 + 40j):
        assert np.polyval(n2, s) / np.polyval(d2, s) == pytest.approx(s * np.polyval(n1, s) / np.polyval(d1, s), rel=1e-12)


# --- independent Lagrangian assembly for longer chains ---------------------------------------

def lagrangian_state_space(masses, frictions, springs, dampers):
    """x' = A x + B va with x = [i_a, q_1, qdot_1, q_2, qdot_2, ...] (a different ordering from
    model.py), from T, V, the Rayleigh function R and the generalized motor force, via sympy."""
    n = len(masses)
    q = sp.symbols(f'q0:{n}')
    qd = sp.symbols(f'qd0:{n}')
    wr = NG * qd[0] / RG                       # rotor speed
    T = sum(sp.Rational(1, 2) * m * v ** 2 for m, v in zip(masses, qd)) + sp.Rational(1, 2) * JM * wr ** 2
    V = sum(sp.Rational(1, 2) * k * (q[j] - q[j + 1]) ** 2 for j, k in enumerate(springs))
    R = (sum(sp.Rational(1, 2) * b * v ** 2 for b, v in zip(frictions, qd)) + sp.Rational(1, 2) * BM * wr ** 2
         + sum(sp.Rational(1, 2) * b * (qd[j] - qd[j + 1]) ** 2 for j, b in enumerate(dampers)))
    Mm = np.array([[float(sp.diff(T, a, b)) for b in qd] for a in qd])
    Km = np.array([[float(sp.diff(V, a, b)) for b in q] for a in q]) if springs else np.zeros((n, n))
    Dm = np.array([[float(sp.diff(R, a, b)) for b in qd] for a in qd])
    force = np.zeros(n)
    force[0] = NG * KT / RG                    # generalized force per ampere on q0 (virtual work)
    Minv = np.linalg.inv(Mm)
    size = 2 * n + 1
    A = np.zeros((size, size))
    B = np.zeros((size, 1))
    pos = [1 + 2 * i for i in range(n)]
    vel = [2 + 2 * i for i in range(n)]
    A[0, 0] = -RA / LA
    A[0, vel[0]] = -(NG * KB / RG) / LA         # back-EMF of the rotor speed
    B[0, 0] = 1 / LA
    for i in range(n):
        A[pos[i], vel[i]] = 1.0
        for j in range(n):
            A[vel[i], pos[j]] = -(Minv @ Km)[i, j]
            A[vel[i], vel[j]] = -(Minv @ Dm)[i, j]
        A[vel[i], 0] = (Minv @ force)[i]
    C = np.zeros((1, size))
    C[0, pos[-1]] = 1.0
    return A, B, C


@pytest.mark.parametrize('n_carts', [3, 4])
def test_longer_chains_agree_with_lagrangian_assembly(rig, n_carts):
    params = with_n_carts(rig, n_carts)
    A, B, C = lagrangian_state_space([M1] + [M2] * (n_carts - 1), [B1] + [B2] * (n_carts - 1),
                                     [KF] * (n_carts - 1), [BF] * (n_carts - 1))
    num, den = model.g1_coefficients(params)
    assert len(den) == 2 * n_carts + 2 and len(num) == n_carts
    for s in (0.5j, 3.0 + 10j, 20j, -2.0 + 60j, 500j):
        g_ss = (C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B))[0, 0]
        assert np.polyval(num, s) / np.polyval(den, s) == pytest.approx(g_ss, rel=1e-9)
    assert np.allclose(np.sort_complex(model.roots_of(den)), np.sort_complex(np.linalg.eigvals(A)), rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize('n_carts', [2, 3, 4])
def test_state_space_matrices_agree_with_lagrangian(rig, n_carts):
    A_l, B_l, C_l = lagrangian_state_space([M1] + [M2] * (n_carts - 1), [B1] + [B2] * (n_carts - 1),
                                           [KF] * (n_carts - 1), [BF] * (n_carts - 1))
    A, B = model.plant_matrices(with_n_carts(rig, n_carts))
    size = 2 * n_carts + 1
    C = model.output_row(n_carts)
    for s in (1j, 7.0 + 30j, 1e3j):
        g_model = (C @ np.linalg.solve(s * np.eye(size) - A, B))[0, 0]
        g_l = (C_l @ np.linalg.solve(s * np.eye(size) - A_l, B_l))[0, 0]
        assert g_model == pytest.approx(g_l, rel=1e-10)
    # Same physics, same eigenvalues (the orderings of the states differ).
    assert np.allclose(np.sort_complex(np.linalg.eigvals(A)), np.sort_complex(np.linalg.eigvals(A_l)),
                       rtol=1e-8, atol=1e-8)


def test_control_objects_match_coefficients(rig):
    num, den = model.g1_coefficients(rig)
    g1, g2 = model.g1(rig), model.g2(rig)
    for s in (2j, 5.0 + 1j):
        assert complex(g1(s)) == pytest.approx(np.polyval(num, s) / np.polyval(den, s), rel=1e-12)
        assert complex(g2(s)) == pytest.approx(s * np.polyval(num, s) / np.polyval(den, s), rel=1e-12)


# --- poles -------------------------------------------------------------------------------------

@pytest.mark.parametrize('n_carts', [1, 2, 3, 4])
def test_g1_poles_in_closed_left_half_plane_with_one_at_origin(rig, n_carts):
    params = one_cart(rig) if n_carts == 1 else with_n_carts(rig, n_carts)
    _, den = model.g1_coefficients(params)
    poles = model.roots_of(den)
    assert np.sum(poles == 0) == 1
    assert np.all(poles[poles != 0].real < 0)
    _, den2 = model.g2_coefficients(params)
    assert np.all(model.roots_of(den2).real < 0)


def test_rig_poles_and_dominant_pole(rig):
    # The 2-cart G2 poles from the monic denominator (numbers printed by numpy.roots of the
    # hand-derived polynomial of test_two_carts_...; checked against the seed's rounding too).
    _, den2 = model.g2_coefficients(rig)
    poles = model.roots_of(den2)
    seed_poles = np.roots(SEED_DEN[:-1])
    assert np.allclose(np.sort_complex(poles), np.sort_complex(seed_poles), rtol=1e-3)
    dom = model.dominant_pole(poles)
    # Slowest envelope: the lightly damped spring mode, Re ~ -4.87 (1/|Re| ~ 0.205 s).
    assert dom['oscillatory'] and dom['pole'].real == pytest.approx(-4.8722, rel=1e-4)
    assert dom['settling_time_2pct'] == pytest.approx(4 / 4.8722, rel=1e-4)
    energy = model.energy_dissipation(model.roots_of(model.g1_coefficients(rig)[1]))
    assert energy['dissipative_except_rigid_body'] and not energy['all_dissipative']
    assert energy['rigid_body_poles'] == 1 and energy['unstable_poles'] == 0


# --- symbolic ------------------------------------------------------------------------------------

@pytest.mark.parametrize('make', [one_cart, lambda p: p], ids=['1 cart', '2 carts'])
def test_symbolic_g1_substituted_equals_numeric_model(rig, make):
    params = make(rig)
    num_s, den_s = symbolic.numeric_coefficients(params)
    num, den = model.g1_coefficients(params)
    assert np.allclose(num_s, num, rtol=1e-12, atol=0)
    assert den_s[-1] == 0.0
    assert np.allclose(den_s[:-1], den[:-1], rtol=1e-12, atol=0)


def test_symbolic_two_cart_formula_has_expected_structure():
    d = symbolic.derive(2)
    sym = d.symbols
    # Numerator: N Kt rg (Bf s + Kf) over La M2 (Jm N^2 + M1 rg^2): the spring-damper path.
    expected_b0 = sym['Kf'] * sym['Kt'] * sym['N'] * sym['rg'] / (
        sym['La'] * sym['M2'] * (sym['Jm'] * sym['N'] ** 2 + sym['M1'] * sym['rg'] ** 2))
    assert sp.simplify(d.num_monic[1] - expected_b0) == 0
    # a1 (s^1 of the monic denominator) contains B2 * Kf * Ra * rg^2: the term the seed dropped.
    a1 = sp.expand(d.den[-2])
    assert a1.coeff(sym['B2']) == sym['Kf'] * sym['Ra'] * sym['rg'] ** 2
    assert d.den_monic[-1] == 0 and d.den_monic[0] == 1
    assert sp.simplify(d.G2 - symbolic.s * d.G1) == 0


def test_symbolic_with_b2_zero_gives_seed_coefficients(rig):
    num, den = symbolic.numeric_coefficients(rig.replace(cart_friction=[B1, 0.0]))
    assert np.all(np.abs(np.array(num) - SEED_NUM) <= 0.005)
    assert np.all(np.abs(np.array(den) - SEED_DEN) <= 0.005)


# --- flexcart model (the command) ----------------------------------------------------------------

def run_model(capsys, *argv):
    import json
    from flexcart_tools import cli
    code = cli.main(['model', *argv])
    out = capsys.readouterr()
    return code, (json.loads(out.out) if '--json' in argv and code == 0 else out.out), out.err


def test_model_command_json_carries_poles_stepinfo_and_seed_error(capsys):
    from scipy import signal
    code, facts, _ = run_model(capsys, '--json')
    assert code == 0
    assert facts['G1']['den'][0] == 1.0 and facts['G1']['den'][-1] == 0.0
    assert facts['G2']['den'] == facts['G1']['den'][:-1]
    poles = np.array([complex(*p) for p in facts['poles_G1']])
    # Independent: the roots of the hand-derived rig denominator (seed rounding aside, 1e-3).
    assert np.allclose(np.sort_complex(poles), np.sort_complex(np.roots(SEED_DEN)), rtol=1e-3, atol=1e-9)
    assert len(facts['poles_G2']) == 4 and all(p[0] < 0 for p in facts['poles_G2'])
    assert facts['zeros_G1'] == [[pytest.approx(-KF / BF, rel=1e-12), 0.0]]
    assert facts['seed_G1_rel_error'] == pytest.approx(2.193e-4, rel=1e-3)
    assert facts['seed_G1_coefficient_errors']['a3'] == pytest.approx(2.193e-4, rel=1e-3)
    assert facts['energy']['dissipative_except_rigid_body'] and facts['energy']['rigid_body_poles'] == 1
    assert facts['dominant_pole']['pole'][0] == pytest.approx(-4.8722, rel=1e-4)
    # G2 step metrics against a dense simulation of the seed's rounded G2 (differs by ~1e-4).
    t = np.linspace(0, 3, 300001)
    _, y = signal.step((SEED_NUM, SEED_DEN[:-1]), T=t)
    final = SEED_NUM[-1] / SEED_DEN[-2]
    si = facts['G2_stepinfo']
    assert si['Overshoot'] == pytest.approx(100 * (y.max() - final) / final, rel=2e-3)
    assert si['PeakTime'] == pytest.approx(t[np.argmax(y)], abs=1e-3)
    assert facts['seed_interpretations'][0]['interpretation'] == 'seed'


def test_model_command_seed_plant_and_seed_reading(capsys):
    code, facts, _ = run_model(capsys, '--json', '--plant', 'seed')
    assert code == 0 and facts['seed_G1_rel_error'] == 0.0
    code, facts, _ = run_model(capsys, '--json', '--interpretation', 'seed')
    assert code == 0 and facts['seed_G1_rel_error'] < 1e-7


def test_model_command_other_chain_lengths_and_text(capsys):
    code, facts, _ = run_model(capsys, '--json', '--carts', '3')
    assert code == 0 and facts['n_carts'] == 3 and len(facts['poles_G1']) == 7   # 2N + 1 states
    assert facts['seed_G1_rel_error'] is None
    code, text, _ = run_model(capsys)
    assert code == 0
    assert 'Dominant pole' in text and '-4.87221 + 19.3344j' in text and 'seed' in text


def test_model_command_bad_input_is_one_line(capsys):
    code, _, err = run_model(capsys, '--carts', '0')
    assert code == 2 and err.startswith('flexcart: error:') and err.count('\n') == 1
    code, _, err = run_model(capsys, '--plant', 'seed', '--carts', '3')
    assert code == 2 and 'seed' in err and err.count('\n') == 1
