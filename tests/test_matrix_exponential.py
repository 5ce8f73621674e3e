"""flexcart_core.matrix_exponential: e^A for the rig's exact step, without scipy.

Expectations: closed forms (rotation, Jordan block, nilpotent, diagonal) and scipy.linalg.expm
on the rig's own augmented ZOH matrices; and that the plant node, stepping and meeting an end
stop, no longer imports scipy (the reason for this module and for root_finding)."""
import math
import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg

from flexcart_core.matrix_exponential import expm
from flexcart_core.model import plant_matrices
from flexcart_core.params import load_params, with_n_carts


@pytest.mark.parametrize('theta', [0.3, 7.0, 1000.0])
def test_rotation_generator_gives_cos_and_sin(theta):
    # e^(theta [[0, 1], [-1, 0]]) = [[cos, sin], [-sin, cos]]; theta = 1000 needs 8 squarings.
    got = expm(theta * np.array([[0.0, 1.0], [-1.0, 0.0]]))
    c, s = math.cos(theta), math.sin(theta)
    np.testing.assert_allclose(got, [[c, s], [-s, c]], rtol=0, atol=1e-12 * max(1.0, theta / 100))


def test_defective_jordan_block_like_a_free_cart():
    # A double eigenvalue with one eigenvector (a cart's position integrating its velocity):
    # e^([[l, 1], [0, l]] t) = e^(l t) [[1, t], [0, 1]].
    lam, t = -14.4, 0.75
    got = expm(np.array([[lam, 1.0], [0.0, lam]]) * t)
    np.testing.assert_allclose(got, math.exp(lam * t) * np.array([[1.0, t], [0.0, 1.0]]), rtol=1e-13)


def test_nilpotent_matrix_gives_its_finite_series():
    n = np.array([[0.0, 2.0, -1.0, 4.0], [0.0, 0.0, 3.0, 0.5], [0.0, 0.0, 0.0, -2.0], [0.0, 0.0, 0.0, 0.0]])
    series = np.eye(4) + n + n @ n / 2 + n @ n @ n / 6          # n^4 = 0
    np.testing.assert_allclose(expm(n), series, rtol=1e-14, atol=1e-14)


def test_diagonal_matrix_gives_the_exponentials_of_its_entries():
    d = np.array([-14.4, 0.0, 3.0, -0.001])      # -14.4 = the armature pole over one 1 ms step
    # 1e-13: e^-14.4 comes out of two squarings of the scaled approximant (scipy takes the
    # diagonal apart and is exact here; over the rig's full matrices it agrees with this, below).
    np.testing.assert_allclose(expm(np.diag(d)), np.diag(np.exp(d)), rtol=1e-13)


def _augmented(params, h):
    a, b = plant_matrices(params)
    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a
    m[:n, n:] = b
    return m * h


@pytest.mark.parametrize('n_carts', [1, 2, 3])
@pytest.mark.parametrize('h', [1e-5, 1e-4, 5e-4, 1e-3, 2e-3, 1e-2, 0.1])
def test_rig_zoh_matrices_agree_with_scipy(n_carts, h):
    m = _augmented(with_n_carts(load_params(), n_carts), h)
    want = scipy.linalg.expm(m)
    assert np.abs(expm(m) - want).max() <= 1e-13 * np.abs(want).max()


def test_rig_zoh_matrices_agree_with_scipy_over_scattered_parameters():
    base = load_params()
    rng = np.random.default_rng(20261224)
    for _ in range(40):
        p = base.replace(masses=tuple(base.masses[k] * rng.uniform(0.2, 5.0) for k in range(2)),
                         spring_stiffness=(base.spring_stiffness[0] * rng.uniform(0.05, 20.0),),
                         armature_inductance=base.armature_inductance * rng.uniform(0.05, 20.0),
                         armature_resistance=base.armature_resistance * rng.uniform(0.2, 5.0))
        m = _augmented(p, rng.choice([1e-4, 1e-3, 2e-3]))
        want = scipy.linalg.expm(m)
        assert np.abs(expm(m) - want).max() <= 1e-12 * np.abs(want).max()


@pytest.mark.parametrize('bad, why', [(np.ones((2, 3)), 'square'), (np.array([[np.nan]]), 'finite')])
def test_bad_matrix_is_refused(bad, why):
    with pytest.raises(ValueError, match=why):
        expm(bad)


def test_plant_node_steps_and_meets_an_end_stop_without_importing_scipy():
    # scipy.linalg's import (~0.2 s) was on the plant's path to sample 0, and scipy.optimize's
    # (~0.45 s, the end-stop root finder) on a realtime plant's; neither is needed now.
    code = ('import sys, rclpy\n'
            'from flexcart_plant.plant_node import PlantNode\n'
            'rclpy.init()\n'
            'node = PlantNode()\n'
            'for _ in range(1500):\n'
            '    node.rig.step(6.0)\n'
            'print(sorted(node.rig.held_carts), sorted(m for m in sys.modules if m == "scipy" or m.startswith("scipy.")))\n'
            'node.destroy_node()\n'
            'rclpy.shutdown()\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == '[0, 1] []'     # both carts held at the stop


def test_zero_rows_give_identity_rows_to_the_bit():
    # A held cart's position and velocity rows are zeroed (rig._constrained_matrices): with rounding
    # left in them its position would creep off the stop, step after step.
    m = _augmented(load_params(), 1e-3)
    m[[0, 2]] = 0.0                    # cart 0 held: its position and velocity rows
    got = expm(m)
    for k in (0, 2, m.shape[0] - 1):   # and the ZOH's input row
        assert got[k].tolist() == np.eye(m.shape[0])[k].tolist()
