"""G1 and G2 as formulas in the rig's parameters, derived with sympy from the equations of motion.

The equations are written in the Laplace domain (zero initial conditions) exactly as the seed
states them, with the rack force fc and the pinion angle theta_g kept as unknowns, and solved as
one linear system; nothing is pre-eliminated by hand (model.py does the hand elimination, so
the two are independent derivations):

    Ra Ia + La s Ia + N Kb s Theta_g = Va                         (KVL + back-EMF)
    Jm N s^2 Theta_g + Bm N s Theta_g = Kt Ia - Fc rg / N          (rotor moments)
    M1 s^2 X1 + B1 s X1 + (Bf1 s + Kf1)(X1 - X2) = Fc              (active cart)
    Mk s^2 Xk + Bk s Xk + (Bf_{k-1} s + Kf_{k-1})(Xk - X_{k-1})
                         + (Bf_k s + Kf_k)(Xk - X_{k+1}) = 0       (passive carts)
    X1 = rg Theta_g                                                (rolling contact)

Symbols (SI): M1..Mn (kg), B1..Bn (N s/m), Kf, Bf (N/m, N s/m; Kf1, Bf1, ... for n > 2),
rg (m), N (-), Kt (N m/A), Kb (V s/rad), Ra (ohm), La (H), Bm (N m s/rad), Jm (kg m^2).
Carts are numbered from 1 here, as in the seed (model.py numbers them from 0).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import sympy as sp

s = sp.Symbol('s')
MOTOR_SYMBOLS = dict(zip(('rg', 'N', 'Kt', 'Kb', 'Ra', 'La', 'Bm', 'Jm'),
                         sp.symbols('rg N Kt Kb Ra La Bm Jm', positive=True)))


def chain_symbols(n_carts: int) -> dict[str, sp.Symbol]:
    """Name -> positive Symbol for an n-cart chain. Couplings are Kf, Bf for the 2-cart rig and
    Kf1.., Bf1.. (between cart j and j+1) for longer chains."""
    if n_carts < 1:
        raise ValueError(f'n_carts must be >= 1, got {n_carts}')
    names = [f'M{i}' for i in range(1, n_carts + 1)] + [f'B{i}' for i in range(1, n_carts + 1)]
    if n_carts == 2:
        names += ['Kf', 'Bf']
    else:
        names += [f'Kf{j}' for j in range(1, n_carts)] + [f'Bf{j}' for j in range(1, n_carts)]
    out = {n: sp.Symbol(n, positive=True) for n in names}
    out.update(MOTOR_SYMBOLS)
    return out


def _couplings(sym: dict, n_carts: int) -> list[tuple[sp.Symbol, sp.Symbol]]:
    if n_carts == 2:
        return [(sym['Kf'], sym['Bf'])]
    return [(sym[f'Kf{j}'], sym[f'Bf{j}']) for j in range(1, n_carts)]


@dataclass(frozen=True)
class SymbolicG1:
    """G1 = X_n/Va and G2 = s G1 as sympy expressions, with their coefficient lists.

    num, den: polynomial coefficients in s (highest power first) of G1 = num/den, cleared of
    fractions and with no common factor; den_monic/num_monic: the same divided by den[0], the
    form the seed prints. G2 has the same numerator and den without its trailing 0.
    """
    n_carts: int
    symbols: dict
    G1: sp.Expr
    G2: sp.Expr
    num: tuple
    den: tuple
    num_monic: tuple
    den_monic: tuple


@lru_cache(maxsize=8)
def derive(n_carts: int = 2) -> SymbolicG1:
    """Solve the Laplace-domain equations of motion for X_n/Va (see the module docstring)."""
    sym = chain_symbols(n_carts)
    rg, N, Kt, Kb, Ra, La, Bm, Jm = (sym[k] for k in ('rg', 'N', 'Kt', 'Kb', 'Ra', 'La', 'Bm', 'Jm'))
    Va = sp.Symbol('Va')
    Ia, Th, Fc = sp.symbols('Ia Theta_g Fc')
    X = sp.symbols(f'X1:{n_carts + 1}')
    couplings = _couplings(sym, n_carts)

    eqs = [sp.Eq(Ra * Ia + La * s * Ia + N * Kb * s * Th, Va),
           sp.Eq(Jm * N * s**2 * Th + Bm * N * s * Th, Kt * Ia - Fc * rg / N),
           sp.Eq(X[0], rg * Th)]
    for k in range(n_carts):
        lhs = sym[f'M{k + 1}'] * s**2 * X[k] + sym[f'B{k + 1}'] * s * X[k]
        if k > 0:
            kf, bf = couplings[k - 1]
            lhs += (bf * s + kf) * (X[k] - X[k - 1])
        if k < n_carts - 1:
            kf, bf = couplings[k]
            lhs += (bf * s + kf) * (X[k] - X[k + 1])
        eqs.append(sp.Eq(lhs, Fc if k == 0 else 0))
    unknowns = [Ia, Th, Fc, *X]
    A, b = sp.linear_eq_to_matrix(eqs, unknowns)
    # Cramer's rule for the last cart's position keeps the expressions polynomial.
    A_last = A.copy()
    A_last[:, len(unknowns) - 1] = b
    G1 = sp.cancel(sp.expand(A_last.det(method='berkowitz')) / sp.expand(A.det(method='berkowitz')) / Va)
    num_expr, den_expr = sp.fraction(sp.factor_terms(G1))
    num_poly = sp.Poly(sp.expand(num_expr), s)
    den_poly = sp.Poly(sp.expand(den_expr), s)
    num = tuple(sp.factor(c) for c in num_poly.all_coeffs())
    den = tuple(sp.factor(c) for c in den_poly.all_coeffs())
    lead = den[0]
    num_monic = tuple(sp.factor(c / lead) for c in num)
    den_monic = tuple(sp.factor(c / lead) for c in den)
    G2 = sp.cancel(s * G1)
    return SymbolicG1(n_carts, sym, G1, G2, num, den, num_monic, den_monic)


def parameter_values(params) -> dict[sp.Symbol, float]:
    """Symbol -> value (SI) from a RigParams (flexcart_core.params)."""
    n = params.n_carts
    sym = chain_symbols(n)
    values = {sym['rg']: params.pinion_radius, sym['N']: params.gear_ratio,
              sym['Kt']: params.torque_constant, sym['Kb']: params.backemf_constant,
              sym['Ra']: params.armature_resistance, sym['La']: params.armature_inductance,
              sym['Bm']: params.motor_friction, sym['Jm']: params.motor_inertia}
    for i in range(n):
        values[sym[f'M{i + 1}']] = params.masses[i]
        values[sym[f'B{i + 1}']] = params.cart_friction[i]
    for (kf, bf), k, b in zip(_couplings(sym, n), params.spring_stiffness, params.spring_damping):
        values[kf] = k
        values[bf] = b
    return values


def numeric_coefficients(params, digits: int = 30) -> tuple[list[float], list[float]]:
    """(num_monic, den_monic) of the symbolic G1 evaluated at `params` (exact rational
    substitution, evaluated to `digits` significant digits, returned as floats)."""
    d = derive(params.n_carts)
    values = {k: sp.Rational(repr(float(v))) for k, v in parameter_values(params).items()}
    num = [float(sp.N(c.subs(values), digits)) for c in d.num_monic]
    den = [float(sp.N(c.subs(values), digits)) for c in d.den_monic]
    return num, den


def formula_text(n_carts: int = 2) -> str:
    """G1 as readable text: the factored fraction and each monic coefficient."""
    d = derive(n_carts)
    num_expr = sp.factor(sum(c * s**(len(d.num) - 1 - i) for i, c in enumerate(d.num)))
    den_expr = sp.collect(sp.expand(sum(c * s**(len(d.den) - 1 - i) for i, c in enumerate(d.den))), s)
    den2_expr = sp.collect(sp.expand(sp.cancel(den_expr / s)), s)
    lines = [f'G1(s) = X{n_carts}(s)/Va(s) = ({sp.sstr(num_expr)})', f'        / ({sp.sstr(den_expr)})', '',
             'normalized (leading denominator coefficient 1):']
    nb, na = len(d.num_monic) - 1, len(d.den_monic) - 1
    for i, c in enumerate(d.num_monic):
        lines.append(f'  b{nb - i} = {sp.sstr(c)}')
    for i, c in enumerate(d.den_monic):
        lines.append(f'  a{na - i} = {sp.sstr(c)}')
    lines += ['', f'G2(s) = s G1(s) = ({sp.sstr(num_expr)})', f'        / ({sp.sstr(den2_expr)})']
    return '\n'.join(lines)
