"""Stages 1-2 of the scan: the closed-loop polynomials of a batch of PD gains, and their roots.

The characteristic polynomial Cd*Gd + Cn*Gn is affine in (Kp, Kd): one broadcast for the whole
batch. A vectorized Routh table rules out the rows that are unstable for sure; the others get the
eigenvalues of their companion matrices.
"""
from __future__ import annotations

import numpy as np

from ..pd import DEFAULT_TAU, controller_coefficients


def pd_loop_polynomials(plant_num, plant_den, kp, kd, tau: float = DEFAULT_TAU,
                        form: str = 'filtered-derivative'):
    """Closed-loop numerator (M, a) and characteristic polynomial (M, n+1), highest power first.

    plant_num/plant_den: (nb,) / (nd,) or per-point (M, nb) / (M, nd); kp, kd: (M,) (V/m, V*s/m)."""
    kp = np.asarray(kp, dtype=float).ravel()
    kd = np.asarray(kd, dtype=float).ravel()
    m = kp.size
    gn = np.atleast_2d(np.asarray(plant_num, dtype=float))
    gd = np.atleast_2d(np.asarray(plant_den, dtype=float))
    (c1, c0), (d1, d0) = controller_coefficients(kp, kd, tau, form)
    nb, nd = gn.shape[1], gd.shape[1]
    # Cn*Gn with Cn = c1 s + c0: length nb + 1.
    open_num = np.zeros((m, nb + 1))
    open_num[:, :nb] += c1[:, None] * gn
    open_num[:, 1:] += c0[:, None] * gn
    # Cd*Gd with Cd = d1 s + d0 (tau s + 1): length nd + 1.
    open_den = np.zeros((max(m, gd.shape[0]), nd + 1))
    open_den[:, :nd] += d1 * gd
    open_den[:, 1:] += d0 * gd
    open_den = np.broadcast_to(open_den, (m, nd + 1))
    char = open_den.copy()
    char[:, nd + 1 - (nb + 1):] += open_num
    if tau == 0.0:
        char = char[:, 1:]
        open_den = open_den[:, 1:]
    # Final value theorem: e_ss = open_den(0)/char(0) (exactly 0 for a type-1 plant).
    with np.errstate(divide='ignore', invalid='ignore'):
        sse = open_den[:, -1] / char[:, -1]
    return open_num, char, sse


def horner(coeffs: np.ndarray, z: np.ndarray):
    """p(z) and p'(z) for rows of real coefficients (M, n+1) at complex points (M, k)."""
    p = np.broadcast_to(coeffs[:, :1], z.shape).astype(complex)
    dp = np.zeros_like(p)
    for j in range(1, coeffs.shape[1]):
        dp = dp * z + p
        p = p * z + coeffs[:, j:j + 1]
    return p, dp


def companion_roots(monic: np.ndarray) -> np.ndarray:
    """Roots of each monic row (M, n+1) as eigenvalues of the batched companion matrices."""
    m, n1 = monic.shape
    n = n1 - 1
    comp = np.zeros((m, n, n))
    comp[:, 0, :] = -monic[:, 1:]
    comp[:, np.arange(1, n), np.arange(n - 1)] = 1.0
    return np.linalg.eigvals(comp)


def routh_first_column(monic: np.ndarray) -> np.ndarray:
    """First column of the Routh table of every row (M, n+1) -> (M, n+1) (vectorized)."""
    m, n1 = monic.shape
    width = (n1 + 1) // 2
    prev = np.zeros((m, width + 1))
    cur = np.zeros((m, width + 1))
    prev[:, :len(range(0, n1, 2))] = monic[:, 0::2]
    cur[:, :len(range(1, n1, 2))] = monic[:, 1::2]
    first = np.empty((m, n1))
    first[:, 0] = prev[:, 0]
    first[:, 1] = cur[:, 0]
    with np.errstate(divide='ignore', invalid='ignore'):
        for i in range(2, n1):
            nxt = np.zeros_like(prev)
            nxt[:, :-1] = (cur[:, :1] * prev[:, 1:] - prev[:, :1] * cur[:, 1:]) / cur[:, :1]
            prev, cur = cur, nxt
            first[:, i] = cur[:, 0]
    return first


def hurwitz_candidates(monic: np.ndarray) -> np.ndarray:
    """Rows that may be Hurwitz: every coefficient positive and no Routh first-column entry
    clearly negative. The rest are unstable for sure; the candidates get their eigenvalues."""
    first = routh_first_column(monic)
    scale = np.max(np.abs(monic), axis=1, keepdims=True)
    clearly_negative = np.any(first < -1e-9 * scale, axis=1)
    # Zero-row rule: an exact zero in the first column makes the next row 0/0 (NaN, or inf);
    # such a polynomial has roots on the axis (or to its right): not Hurwitz.
    undefined = ~np.all(np.isfinite(first), axis=1)
    return np.all(monic > 0.0, axis=1) & ~clearly_negative & ~undefined
