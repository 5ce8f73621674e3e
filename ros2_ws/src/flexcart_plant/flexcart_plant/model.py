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


def _tf_coefficients(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator of C (sI - A)^-1 B, normalized to a monic denominator.

    den = det(sI - A) from the eigenvalues; num from det(sI - A + B C) - det(sI - A), which
    holds for single-input single-output systems with D = 0 (matrix determinant lemma).
    """
    poles = np.linalg.eigvals(A)
    # The chain has no spring to ground: its rigid-body pole is exactly 0 (round-off says 1e-13).
    poles[np.abs(poles) < 1e-9 * np.max(np.abs(poles))] = 0.0
    den = np.real(np.poly(poles))
    closed = np.real(np.poly(np.linalg.eigvals(A - B @ C)))
    num = closed - den
    # Strip the leading (numerically tiny) coefficients: the relative degree is at least 1.
    scale = np.max(np.abs(num))
    first = int(np.argmax(np.abs(num) > 1e-9 * scale))
    return num[first:], den


def g1_coefficients(params: RigParams) -> tuple[np.ndarray, np.ndarray]:
    """(num, den) of G1 = X_last / Va, monic denominator, highest power first."""
    A, B = plant_matrices(params)
    return _tf_coefficients(A, B, output_row(params.n_carts))


def g1(params: RigParams):
    """G1(s) = X_{N-1}(s)/Va(s) as a python-control TransferFunction."""
    import control
    num, den = g1_coefficients(params)
    return control.tf(num, den)


def g2(params: RigParams):
    """G2(s) = s G1(s): passive-cart velocity per volt."""
    import control
    num, den = g1_coefficients(params)
    # s * num / den with the free integrator of den cancelled exactly (its last coefficient is 0).
    assert den[-1] == 0.0, 'G1 has a pole at the origin by construction'
    return control.tf(num, den[:-1])


def seed_g1():
    """The seed's printed numeric G1 as a TransferFunction."""
    import control
    return control.tf(list(SEED_G1_NUM), list(SEED_G1_DEN))
