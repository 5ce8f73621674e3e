"""flexcart_core.root_finding.brent_root: the end-stop event times of the rig, without scipy.

Expectations: closed-form roots, scipy.optimize.brentq on the same functions, and a bound on
evaluations that bisection alone would not meet."""
import math

import pytest
from scipy.optimize import brentq

from flexcart_core.root_finding import brent_root


CASES = [  # f, a, b, the exact root
    (lambda x: x * x - 2.0, 0.0, 2.0, math.sqrt(2.0)),
    (lambda x: math.cos(x) - x, 0.0, 1.0, 0.7390851332151607),      # the Dottie number
    (lambda x: math.exp(-1e4 * x) - 0.5, 0.0, 1e-3, math.log(2.0) / 1e4),   # an armature-fast decay
    (lambda x: (x - 3e-4) ** 3, 0.0, 1e-3, 3e-4),                    # a triple root (slow: bisection)
    (lambda x: math.tanh(50.0 * (x - 0.1)), -1.0, 1.0, 0.1),
    (lambda x: -(x - 7e-4) * (1.0 + 1e3 * x), 0.0, 1e-3, 7e-4),       # decreasing through the root
]


@pytest.mark.parametrize('f, a, b, root', CASES)
def test_root_within_the_tolerance_of_the_closed_form_and_of_brentq(f, a, b, root):
    # Brent's method keeps a sign change bracketed: the root is within xtol + 4 eps |x| of the
    # answer even where f is flat (the triple root); 1e-16 for the closed form's own rounding.
    xtol = 1e-13
    got = brent_root(f, a, b, xtol)
    assert abs(got - root) <= xtol + 4 * 2.3e-16 * abs(root) + 1e-16
    assert abs(got - brentq(f, a, b, xtol=xtol)) <= 2 * xtol + 8 * 2.3e-16 * abs(root) + 1e-16


def test_smooth_roots_take_far_fewer_evaluations_than_bisection():
    # Bisection to 1e-13 over a 1e-3 bracket takes 34 halvings; Brent's interpolation ~10.
    calls = []

    def f(x):
        calls.append(x)
        return math.exp(-1e4 * x) - 0.5
    brent_root(f, 0.0, 1e-3, 1e-13)
    assert len(calls) <= 15


def test_a_zero_at_an_end_is_that_end():
    assert brent_root(lambda x: x, 0.0, 1.0, 1e-12) == 0.0
    assert brent_root(lambda x: x - 1.0, 0.0, 1.0, 1e-12) == 1.0


@pytest.mark.parametrize('f, why', [(lambda x: x * x + 1.0, 'opposite signs')])
def test_no_bracket_is_refused(f, why):
    with pytest.raises(ValueError, match=why):
        brent_root(f, -1.0, 1.0, 1e-12)


def test_a_bad_tolerance_is_refused():
    with pytest.raises(ValueError, match='xtol'):
        brent_root(lambda x: x, -1.0, 1.0, 0.0)
