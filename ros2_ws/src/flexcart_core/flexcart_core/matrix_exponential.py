"""The matrix exponential for the rig's exact step, in numpy alone.

    expm(A) = e^A, by scaling and squaring with the [13/13] Pade approximant
    (N. J. Higham, "The scaling and squaring method for the matrix exponential revisited",
    SIAM J. Matrix Anal. Appl. 26(4), 2005: Algorithm 2.3 with its m = 13 branch only).

Why not scipy.linalg.expm, which the offline workbench uses: importing scipy.linalg costs the
plant node ~0.2 s before its first sample (scipy 1.17's array-API layer clones the numpy
namespace at import, which imports numpy.testing, numpy.f2py and numpy.ma), and that import was
on the graph's start-up path. The rig's matrices are small (2 n_carts + 2 rows) and their exact
step is computed once per configuration, so a dense [13/13] approximant costs nothing, and it
agrees with scipy's expm to within 1e-13 of the largest element over the rig's steps
(tests/test_matrix_exponential.py).
"""
from __future__ import annotations

import math

import numpy as np

# Coefficients b_0..b_13 of the [13/13] Pade approximant (Higham 2005, Table 2.3 / eq. 2.4).
_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
           129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
           40840800.0, 960960.0, 16380.0, 182.0, 1.0)
# Largest 1-norm for which the [13/13] approximant's backward error is below the unit roundoff
# (Higham 2005, Table 2.3): larger matrices are scaled by 2^-s to it and the result squared s times.
_THETA13 = 5.371920351148152


def expm(a: np.ndarray) -> np.ndarray:
    """e^a of a square, finite, real matrix (a new float64 array)."""
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f'expm needs a square matrix, got shape {a.shape}')
    if not np.isfinite(a).all():
        raise ValueError('expm needs a finite matrix')
    norm1 = float(np.abs(a).sum(axis=0).max()) if a.size else 0.0
    squarings = max(0, math.ceil(math.log2(norm1 / _THETA13))) if norm1 > _THETA13 else 0
    a = a * 2.0 ** -squarings
    b = _PADE13
    eye = np.eye(a.shape[0])
    a2 = a @ a
    a4 = a2 @ a2
    a6 = a4 @ a2
    u = a @ (a6 @ (b[13] * a6 + b[11] * a4 + b[9] * a2) + b[7] * a6 + b[5] * a4 + b[3] * a2 + b[1] * eye)
    v = a6 @ (b[12] * a6 + b[10] * a4 + b[8] * a2) + b[6] * a6 + b[4] * a4 + b[2] * a2 + b[0] * eye
    r = np.linalg.solve(v - u, v + u)
    for _ in range(squarings):
        r = r @ r
    # A zero row of a gives that row of the identity (d/dt e^(a t) = a e^(a t)), set exactly: the
    # solve leaves rounding in it, and in the rig those rows are the held carts' positions (they
    # must stay on the stop to the bit) and the ZOH's input row.
    zero_rows = ~a.any(axis=1)
    if zero_rows.any():
        r[zero_rows] = eye[zero_rows]
    return r
