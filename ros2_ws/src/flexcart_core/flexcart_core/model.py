"""The continuous-time linear model of an N-cart chain driven by the IP02 motor.

State vector (length 2N+1), SI units:
    x = [x_0 .. x_{N-1},  v_0 .. v_{N-1},  i_a]
positions (m), velocities (m/s), armature current (A). Input: armature voltage va (V).
Cart 0 is the active cart on the rack (x_0 = rg * theta_g); cart N-1 is the controlled one.

Equations (seed, restated in ../PROBLEM.md):
    La i' = va - Ra i - N Kb theta_g'                         (armature, back-EMF)
    Jm N theta_g'' + Bm N theta_g' = Kt i - fc rg / N          (rotor, seen at the pinion)
    M_0 x_0'' + B_0 x_0' + coupling forces = fc                 (active cart)
    M_k x_k'' + B_k x_k' + coupling forces = 0                  (passive carts)
Eliminating fc with theta_g = x_0 / rg puts the reflected rotor inertia Jm N^2/rg^2 and
friction Bm N^2/rg^2 on cart 0, and the motor force N Kt / rg per ampere.

Transfer functions come from exact polynomial arithmetic on the chain (g1_polynomials), not from
the state-space matrices, so their coefficients carry no eigenvalue round-off; plant_matrices is
the same physics in state-space form (the rig simulation uses it; tests check both agree).

Against the seed's printed G1 (seed_comparison): the physical derivation matches the numerator
to print precision and the denominator to 2.2e-4; leaving out the passive cart's friction B2
(interpretation 'seed') reproduces every printed coefficient to its last digit.
"""
from __future__ import annotations

import numpy as np

from .params import RigParams

# The seed's printed G1 = X2/Va (normalized, leading denominator coefficient 1).
SEED_G1_NUM = (106604.95, 6880865.21)
SEED_G1_DEN = (1.0, 14456.76, 280415.99, 7100018.02, 55372388.44, 0.0)


def state_labels(n_carts: int) -> list[str]:
    return ([f'x{i}' for i in range(n_carts)] + [f'v{i}' for i in range(n_carts)] + ['i_a'])


def reflected_motor(params: RigParams) -> tuple[float, float, float]:
    """(extra mass kg, extra viscous friction N*s/m, force per ampere N/A) the motor adds to cart 0."""
    ratio = params.gear_ratio / params.pinion_radius
    return (params.motor_inertia * ratio ** 2, params.motor_friction * ratio ** 2,
            params.torque_constant * ratio)


def plant_matrices(params: RigParams) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of x' = A x + B va for the state order documented above."""
    n = params.n_carts
    m_extra, b_extra, force_per_amp = reflected_motor(params)
    masses = np.array(params.masses, dtype=float)
    masses[0] += m_extra
    friction = np.array(params.cart_friction, dtype=float)
    friction[0] += b_extra
    # Stiffness and damping matrices of the chain (springs between neighbours).
    K = np.zeros((n, n))
    D = np.diag(friction)
    for j, (k, b) in enumerate(zip(params.spring_stiffness, params.spring_damping)):
        idx = np.ix_([j, j + 1], [j, j + 1])
        K[idx] += k * np.array([[1.0, -1.0], [-1.0, 1.0]])
        D[idx] += b * np.array([[1.0, -1.0], [-1.0, 1.0]])
    size = 2 * n + 1
    A = np.zeros((size, size))
    B = np.zeros((size, 1))
    A[:n, n:2 * n] = np.eye(n)
    A[n:2 * n, :n] = -K / masses[:, None]
    A[n:2 * n, n:2 * n] = -D / masses[:, None]
    A[n, 2 * n] = force_per_amp / masses[0]
    # Back-EMF: N Kb theta_g' = (N Kb / rg) v_0
    A[2 * n, n] = -params.gear_ratio * params.backemf_constant / params.pinion_radius / params.armature_inductance
    A[2 * n, 2 * n] = -params.armature_resistance / params.armature_inductance
    B[2 * n, 0] = 1.0 / params.armature_inductance
    return A, B


def output_row(n_carts: int, cart: int | None = None, quantity: str = 'position') -> np.ndarray:
    """C row picking the position (or velocity) of `cart` (default: the last, controlled cart)."""
    cart = n_carts - 1 if cart is None else cart
    row = np.zeros((1, 2 * n_carts + 1))
    row[0, cart if quantity == 'position' else n_carts + cart] = 1.0
    return row


def state_space(params: RigParams):
    """python-control StateSpace with input va and outputs: every state (order above)."""
    import control
    A, B = plant_matrices(params)
    n = A.shape[0]
    return control.ss(A, B, np.eye(n), np.zeros((n, 1)),
                      inputs=['va'], outputs=state_labels(params.n_carts), states=state_labels(params.n_carts))


def _chain_polynomials(params: RigParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Polynomials (highest power first) of the chain's mechanical impedance Z(s) = M s^2 + D s + K
    (cart 0 carrying the reflected rotor): (det Z / s, cofactor(0, 0), cofactor(0, N-1)).

    Z is tridiagonal, so its determinant is a continuant, built exactly with polynomial
    products; cofactor(0, N-1) of a tridiagonal matrix is the product of the couplings
    (Bf_j s + Kf_j). det Z(0) = det K = 0 (no spring to ground): the rigid-body factor s is
    divided out exactly instead of being left to round-off.
    """
    n = params.n_carts
    m_extra, b_extra, _ = reflected_motor(params)
    masses = np.array(params.masses, dtype=float)
    masses[0] += m_extra
    friction = np.array(params.cart_friction, dtype=float)
    friction[0] += b_extra
    couplings = [np.array([b, k], dtype=float) for k, b in zip(params.spring_stiffness, params.spring_damping)]
    diagonal = []
    for i in range(n):
        d = np.array([masses[i], friction[i], 0.0])
        if i > 0:
            d = np.polyadd(d, couplings[i - 1])
        if i < n - 1:
            d = np.polyadd(d, couplings[i])
        diagonal.append(d)

    def continuant(first: int) -> np.ndarray:
        """det of Z[first:, first:] by the three-term recursion from the last cart up."""
        below, current = np.array([1.0]), diagonal[n - 1]
        for i in range(n - 2, first - 1, -1):
            below, current = current, np.polysub(np.polymul(diagonal[i], current),
                                                 np.polymul(np.polymul(couplings[i], couplings[i]), below))
        return current

    det_z = continuant(0)
    # The constant term is det K = 0 exactly; drop it (division by s).
    det_z_over_s = det_z[:-1]
    cof00 = continuant(1) if n > 1 else np.array([1.0])
    cof0_last = np.array([1.0])
    for c in couplings:
        cof0_last = np.polymul(cof0_last, c)
    return det_z_over_s, cof00, cof0_last


def _trim(poly: np.ndarray) -> np.ndarray:
    poly = np.atleast_1d(np.asarray(poly, dtype=float))
    nz = np.flatnonzero(poly != 0.0)
    return poly[nz[0]:] if nz.size else np.array([0.0])


def g1_polynomials(params: RigParams, interpretation: str = 'physical') -> tuple[np.ndarray, np.ndarray]:
    """Unnormalized (num, den) of G1 = X_{N-1}/Va (m/V), highest power first.

    With F = N Kt / rg (N per A) and Ke = N Kb / rg (V per m/s):
        G1 = F cof(0, N-1) / ( s [ (La s + Ra) det Z / s + Ke F cof(0, 0) ] ).
    """
    params = interpreted_params(params, interpretation)
    _, _, force_per_amp = reflected_motor(params)
    backemf_per_speed = params.gear_ratio * params.backemf_constant / params.pinion_radius
    det_z_over_s, cof00, cof0_last = _chain_polynomials(params)
    armature = np.array([params.armature_inductance, params.armature_resistance])
    reduced = np.polyadd(np.polymul(armature, det_z_over_s), backemf_per_speed * force_per_amp * cof00)
    den = np.append(reduced, 0.0)   # times s: the free rigid-body integrator
    num = force_per_amp * cof0_last
    return _trim(num), _trim(den)


def g1_coefficients(params: RigParams, interpretation: str = 'physical') -> tuple[np.ndarray, np.ndarray]:
    """(num, den) of G1 = X_last / Va, monic denominator, highest power first.

    The last denominator coefficient is exactly 0 (the rigid-body pole at s = 0).
    `interpretation` selects a reading of the parameters (see SEED_INTERPRETATIONS); the default
    'physical' is the derivation from the equations of motion with every term kept.
    """
    num, den = g1_polynomials(params, interpretation)
    return num / den[0], den / den[0]


def g2_coefficients(params: RigParams, interpretation: str = 'physical') -> tuple[np.ndarray, np.ndarray]:
    """(num, den) of G2 = s G1 = V_last / Va ((m/s)/V): the free integrator cancelled exactly."""
    num, den = g1_coefficients(params, interpretation)
    assert den[-1] == 0.0, 'G1 has a pole at the origin by construction'
    return num, den[:-1]


def g1(params: RigParams, interpretation: str = 'physical'):
    """G1(s) = X_{N-1}(s)/Va(s) (m/V) as a python-control TransferFunction."""
    import control
    num, den = g1_coefficients(params, interpretation)
    return control.tf(num, den)


def g2(params: RigParams, interpretation: str = 'physical'):
    """G2(s) = s G1(s): passive-cart velocity per volt ((m/s)/V), free integrator cancelled."""
    import control
    num, den = g2_coefficients(params, interpretation)
    return control.tf(num, den)


# ---------------------------------------------------------------------------------------------
# Readings of the parameters, and the comparison with the seed's printed G1.
#
# The physical derivation matches the seed's numerator to print precision but its denominator
# only to ~2e-4. Each entry below is one candidate reading of the seed's parameters or equations,
# expressed as a change of the parameters (a structural reading such as "Jm reflected with N
# instead of N^2" is the same as scaling Jm by 1/N). seed_interpretation_table() scores them all.
# Finding (see seed_interpretation_table): 'seed' = the passive cart's viscous friction B2 left
# out reproduces every printed coefficient within half a unit of its last printed digit.

_OZ_IN = 0.0070615518      # N*m per oz-in
_RPM = 2.0 * np.pi / 60.0  # rad/s per rpm


def _passive_friction_zero(p: RigParams) -> RigParams:
    return p.replace(cart_friction=(p.cart_friction[0],) + (0.0,) * (p.n_carts - 1))


SEED_INTERPRETATIONS: dict[str, tuple[str, object]] = {
    'physical': ('every term of the equations of motion, parameters as in the file (default)',
                 lambda p: p),
    'seed': ("passive cart viscous friction B2 left out (B2 = 0): reproduces the seed's G1",
             _passive_friction_zero),
    'no-active-cart-friction': ('active cart friction B1 left out (B1 = 0)',
                                lambda p: p.replace(cart_friction=(0.0,) + tuple(p.cart_friction[1:]))),
    'no-cart-friction': ('both cart frictions left out (B1 = B2 = 0)',
                         lambda p: p.replace(cart_friction=(0.0,) * p.n_carts)),
    'no-motor-friction': ('motor shaft friction Bm left out',
                          lambda p: p.replace(motor_friction=0.0)),
    'bm-linear': ('Bm read literally as N*s/(m*rad): a linear friction on the active cart, not reflected '
                  'through N^2/rg^2', lambda p: p.replace(
                      motor_friction=p.motor_friction * (p.pinion_radius / p.gear_ratio) ** 2)),
    'bm-single-N': ('Bm reflected with N/rg^2 instead of N^2/rg^2',
                    lambda p: p.replace(motor_friction=p.motor_friction / p.gear_ratio)),
    'no-motor-inertia': ('rotor inertia Jm left out', lambda p: p.replace(motor_inertia=0.0)),
    'jm-single-N': ('Jm reflected with N/rg^2 instead of N^2/rg^2',
                    lambda p: p.replace(motor_inertia=p.motor_inertia / p.gear_ratio)),
    'kb-datasheet': ('Kb from the motor table, 0.804 mV/rpm = 0.0076777 V*s/rad',
                     lambda p: p.replace(backemf_constant=0.804e-3 / _RPM)),
    'kt-datasheet': ('Kt from the motor table, 1.088 oz-in/A = 0.0076830 N*m/A',
                     lambda p: p.replace(torque_constant=1.088 * _OZ_IN)),
}


def interpreted_params(params: RigParams, interpretation: str = 'physical') -> RigParams:
    """The parameters as read by `interpretation` (a key of SEED_INTERPRETATIONS)."""
    try:
        return SEED_INTERPRETATIONS[interpretation][1](params)
    except KeyError:
        from .params import ParamsError
        raise ParamsError(f'interpretation: unknown {interpretation!r} '
                          f'(known: {", ".join(SEED_INTERPRETATIONS)})') from None


def _coefficient_labels() -> list[str]:
    return ['b1', 'b0', 'a4', 'a3', 'a2', 'a1']   # seed's names, after normalizing a5 = 1


def seed_comparison(params: RigParams, interpretation: str = 'physical') -> dict:
    """Relative error of each coefficient of the derived 2-cart G1 against the seed's printed G1.

    Returns {'interpretation', 'description', 'coefficients': {label: {'derived', 'seed',
    'rel_error', 'print_resolution'}}, 'max_rel_error', 'within_print_precision'}.
    rel_error = (derived - seed)/|seed|; print_resolution = 0.005/|seed| (the seed prints two
    decimals, so a faithful reproduction is within half a unit of the last digit). The monic
    leading 1 and the trailing exact 0 of the denominator are not compared.
    """
    if params.n_carts != 2:
        from .params import ParamsError
        raise ParamsError(f"carts: the seed's G1 is for 2 carts, got {params.n_carts}")
    num, den = g1_coefficients(params, interpretation)
    derived = list(num) + list(den[1:-1])
    seed = list(SEED_G1_NUM) + list(SEED_G1_DEN[1:-1])
    coefficients = {}
    for label, d, s in zip(_coefficient_labels(), derived, seed):
        coefficients[label] = {'derived': float(d), 'seed': float(s), 'rel_error': float((d - s) / abs(s)),
                               'print_resolution': 0.005 / abs(s)}
    return {
        'interpretation': interpretation,
        'description': SEED_INTERPRETATIONS[interpretation][0],
        'coefficients': coefficients,
        'max_rel_error': max(abs(c['rel_error']) for c in coefficients.values()),
        'within_print_precision': all(abs(c['rel_error']) <= c['print_resolution'] for c in coefficients.values()),
    }


def seed_interpretation_table(params: RigParams) -> list[dict]:
    """seed_comparison for every reading in SEED_INTERPRETATIONS, best match first."""
    rows = [seed_comparison(params, name) for name in SEED_INTERPRETATIONS]
    return sorted(rows, key=lambda r: r['max_rel_error'])


# ---------------------------------------------------------------------------------------------
# Poles, zeros and what they mean for the open-loop responses.

def roots_of(poly) -> np.ndarray:
    """Roots of a polynomial (highest power first), exact zeros kept exact, sorted by real part
    descending (slowest first) then by imaginary part."""
    poly = _trim(poly)
    k = 0
    while poly.size > 1 and poly[-1] == 0.0:
        poly = poly[:-1]
        k += 1
    r = np.concatenate([np.zeros(k, dtype=complex), np.roots(poly).astype(complex)])
    # A repeated real root (the chain's (Bf s + Kf)^(N-1) zeros) comes back split by ~sqrt(eps)
    # into a complex pair; put it back on the real axis.
    split = np.abs(r.imag) < 1e-6 * np.abs(r)
    r[split] = r[split].real
    return np.array(sorted(r, key=lambda z: (-z.real, -z.imag)))


def pole_report(poles) -> list[dict]:
    """For each pole: value, time constant 1/|Re| (s), natural frequency |p| (rad/s), damping
    ratio -Re/|p|, and its energy role: 'dissipative' (Re < 0, the mode's energy decays),
    'rigid-body' (p = 0, the free translation: marginal, stores no energy), 'unstable' (Re > 0),
    'marginal-oscillatory' (Re = 0, Im != 0)."""
    rows = []
    for p in poles:
        p = complex(p)
        if p == 0:
            role = 'rigid-body'
        elif p.real < 0:
            role = 'dissipative'
        elif p.real > 0:
            role = 'unstable'
        else:
            role = 'marginal-oscillatory'
        rows.append({'pole': p, 'time_constant': (1.0 / abs(p.real)) if p.real != 0 else float('inf'),
                     'natural_frequency': abs(p), 'damping_ratio': (-p.real / abs(p)) if p != 0 else float('nan'),
                     'role': role})
    return rows


def dominant_pole(poles) -> dict:
    """The pole that sets the settling time of a step response: the non-zero pole with the
    smallest |Re| (its envelope exp(Re t) decays last). time_constant = 1/|Re| (s);
    settling_time_2pct ~ 4/|Re| (s), since exp(-4) ~ 1.8 % < 2 %."""
    candidates = [complex(p) for p in poles if complex(p) != 0]
    if not candidates:
        raise ValueError('no non-zero pole')
    p = max(candidates, key=lambda z: (z.real, abs(z.imag)))
    sigma = abs(p.real)
    return {'pole': p, 'time_constant': 1.0 / sigma if sigma else float('inf'),
            'settling_time_2pct': 4.0 / sigma if sigma else float('inf'),
            'oscillatory': abs(p.imag) > 0, 'damped_frequency': abs(p.imag)}


def energy_dissipation(poles) -> dict:
    """Whether the modes dissipate energy: every non-zero pole has Re < 0. A pole at 0 is the
    rigid-body translation of the chain, the integrator from velocity to position: with no
    spring to ground the common position stores no energy, so that mode is marginal (neither
    stores nor dissipates), while every other mode's energy decays as exp(2 Re(p) t)."""
    rows = pole_report(poles)
    return {'all_dissipative': all(r['role'] == 'dissipative' for r in rows),
            'dissipative_except_rigid_body': all(r['role'] in ('dissipative', 'rigid-body') for r in rows),
            'rigid_body_poles': sum(r['role'] == 'rigid-body' for r in rows),
            'unstable_poles': sum(r['role'] == 'unstable' for r in rows)}
