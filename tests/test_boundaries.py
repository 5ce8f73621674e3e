"""Right at the boundaries (issue 15): marginal stability, near-boundary gain pairs whose step
response lasts for hours, and both end stops of the rig.

Expected values are derived independently of the code under test: exact root sets chosen by
hand, and for the near-boundary pairs a partial-fraction solution in 50-digit arithmetic
(mpmath: polyroots, residues, the slow pair's analytic peak times, bisection on |e(t)| = band),
instead of the state-space propagation that lti_stepinfo and the batched march use.
"""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import mpmath as mp
import numpy as np
import pytest

from flexcart_core import model
from flexcart_core.params import load_params
from flexcart_core.rig import Rig
from flexcart_core.closedloop import closed_loop
from flexcart_core.scan import loop_metrics, scan_gain_plane
from flexcart_core.scan.polynomials import hurwitz_candidates
from flexcart_core.stepinfo import STABILITY_TOL, lti_stepinfo, strictly_stable

ROOT = Path(__file__).resolve().parents[1]
SEED_NUM, SEED_DEN = np.array(model.SEED_G1_NUM, float), np.array(model.SEED_G1_DEN, float)


# ------------------------------------------------------------------------------------------
# Marginal stability: the two checks, each on its own
# ------------------------------------------------------------------------------------------

def test_roots_on_the_axis_or_at_the_stability_margin_are_not_stable():
    # Exact real parts 0 (a pole at 0, a pair on the imaginary axis): not stable.
    assert not strictly_stable(np.array([-1.0, 0.0]))
    assert not strictly_stable(np.array([-1.0, 1j, -1j]))
    # Round-off size real parts of either sign: not stable.
    assert not strictly_stable(np.array([-1.0, -7.8e-16 + 1j, -7.8e-16 - 1j]))
    # Exactly at the stated margin -STABILITY_TOL * scale: still marginal; just inside: stable.
    assert not strictly_stable(np.array([-2.0, -STABILITY_TOL * 2.0 + 1j, -STABILITY_TOL * 2.0 - 1j]))
    assert strictly_stable(np.array([-2.0, -2.5 * STABILITY_TOL * 2.0 + 1j, -2.5 * STABILITY_TOL * 2.0 - 1j]))
    assert strictly_stable(np.array([-1.0, -1e-3 + 1j, -1e-3 - 1j]))
    assert not strictly_stable(np.array([-1.0, 1e-3 + 1j]))
    assert not strictly_stable(np.array([], complex))


def test_routh_precheck_rejects_a_zero_coefficient_and_a_zero_row():
    # s^3 + s^2 + s: a pole at 0 (coefficient exactly 0); s^3 + s^2 + s + 1 = (s+1)(s^2+1): the
    # Routh s^1 row is all zero. Neither may reach the eigenvalue stage as a candidate.
    rows = np.array([[1.0, 1.0, 1.0, 0.0],      # pole at 0
                     [1.0, 1.0, 1.0, 1.0],      # pair on the axis
                     [1.0, 6.0, 11.0, 6.0],     # (s+1)(s+2)(s+3): Hurwitz
                     [1.0, 2.0, 2.0, 1.0]])     # (s+1)(s^2+s+1): Hurwitz
    assert hurwitz_candidates(rows).tolist() == [False, False, True, True]


def test_marginal_loops_are_not_stable_in_the_scan_core_and_in_closed_loop_alike():
    # loop_metrics on (s+1)(s^2+1) and s(s+1)(s+2); then the same through closed_loop and the scan.
    char = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, 3.0, 2.0, 0.0], [1.0, 6.0, 11.0, 6.0]])
    num = np.array([[0.0, 0.0, 0.0, 1.0]] * 3)
    out = loop_metrics(num, char, np.zeros(3))
    assert out['stable'].tolist() == [False, False, True]
    assert np.isnan(out['settling_time'][:2]).all()
    # Plant 1/(s^3 + s^2 + s), kp = 1, kd = 0, tau = 0: char = s^3 + s^2 + s + 1.
    loop = closed_loop([1.0], [1.0, 1.0, 1.0, 0.0], 1.0, 0.0, tau=0.0)
    assert loop.den.tolist() == [1.0, 1.0, 1.0, 1.0]
    assert loop.stable is False
    assert all(math.isnan(v) for v in loop.stepinfo.values())
    assert math.isnan(loop.sse) and not loop.feasible
    r = scan_gain_plane([1.0], [1.0, 1.0, 1.0, 0.0], [1.0, 0.5, 2.0], [0.0], tau=0.0)
    # kp = 0.5: s^3+s^2+s+0.5 is Hurwitz (1*1 > 0.5); kp = 1 marginal; kp = 2 unstable (1 < 2).
    assert r.stable[:, 0].tolist() == [False, True, False]
    assert lti_stepinfo([1.0], [1.0, 1.0, 1.0, 1.0])['SettlingTime'] != lti_stepinfo([1.0], [1.0, 1.0, 1.0, 1.0])[
        'SettlingTime']     # NaN: no settling of a marginal loop, and no exception


# ------------------------------------------------------------------------------------------
# Near-boundary gain pairs: stepinfo derived in 50-digit partial fractions
# ------------------------------------------------------------------------------------------

def _mp_reference(num, den, band_frac=0.02):
    """(settling time, overshoot %) of num/den's unit step by partial fractions in mpmath."""
    mp.mp.dps = 50
    den = [mp.mpf(float(c)) for c in den]
    num = [mp.mpf(float(c)) for c in num]
    lead = den[0]
    den = [c / lead for c in den]
    num = [c / lead for c in num]
    poles = mp.polyroots(den, maxsteps=200, extraprec=200)
    dden = [c * (len(den) - 1 - i) for i, c in enumerate(den[:-1])]
    res = [mp.polyval(num, p) / (p * mp.polyval(dden, p)) for p in poles]
    y_final = num[-1] / den[-1]
    band = band_frac * abs(y_final)

    def e(t):
        return mp.re(sum(r * mp.exp(p * t) for r, p in zip(res, poles)))

    # The slow pair (largest real part): after the other modes have died its peaks of |e| sit
    # at omega t + theta = atan(-sigma/omega) + k pi.
    k_slow = max(range(len(poles)), key=lambda k: (mp.re(poles[k]), mp.im(poles[k])))
    p, r = poles[k_slow], res[k_slow]
    sigma, omega, theta = -mp.re(p), mp.im(p), mp.arg(r)
    assert omega > 0
    t_b = mp.log(2 * abs(r) / band) / sigma               # envelope 2|r| e^{-sigma t} = band
    k = int(mp.floor((omega * t_b + theta - mp.atan(-sigma / omega)) / mp.pi)) + 3
    peak = lambda k: (mp.atan(-sigma / omega) + k * mp.pi - theta) / omega   # noqa: E731
    while abs(e(peak(k))) <= band:
        k -= 1
    # From that last peak outside the band to the next zero of cos: |e| falls through the band once.
    lo, hi = peak(k), peak(k) + mp.pi / (2 * omega)
    f = lambda t: abs(e(t)) - band                         # noqa: E731
    assert f(lo) > 0 > f(hi)
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
    ts = float(lo)
    # Overshoot: the largest maximum of e over [0, 20 s] (every other mode has died by then,
    # and the slow pair's peaks only shrink): a dense float grid, then mpmath on e'(t) = 0.
    tt = np.linspace(0.0, 20.0, 400_001)
    P = np.array([complex(q) for q in poles])
    R = np.array([complex(q) for q in res])
    ev = np.real(np.exp(np.outer(tt, P)) @ R)
    i = int(np.argmax(ev))
    de = lambda t: mp.re(sum(r_ * p_ * mp.exp(p_ * t) for r_, p_ in zip(res, poles)))   # noqa: E731
    t_pk = mp.findroot(de, (mp.mpf(tt[i - 1]), mp.mpf(tt[i + 1])), solver='anderson')
    os_ = float(100 * e(t_pk) / abs(y_final))
    return ts, os_


# kp = 39: the slow pair crosses the axis between kd = -6.805 (unstable) and -6.8.
NEAR_BOUNDARY = [(39.0, -6.8), (39.0, -6.79), (39.0, -6.8003)]


@pytest.mark.parametrize('kp,kd', NEAR_BOUNDARY)
def test_near_boundary_pairs_get_exact_stepinfo(kp, kd):
    loop = closed_loop(SEED_NUM, SEED_DEN, kp, kd)
    assert loop.stable
    ts_ref, os_ref = _mp_reference(loop.num, loop.den)
    assert ts_ref > 500.0        # a long, lightly damped response (the old code refused the first)
    assert loop.stepinfo['SettlingTime'] == pytest.approx(ts_ref, abs=1e-4)
    assert loop.stepinfo['Overshoot'] == pytest.approx(os_ref, abs=1e-3)
    r = scan_gain_plane(SEED_NUM, SEED_DEN, [kp], [kd])
    assert r.stable[0, 0]
    assert r.settling_time[0, 0] == pytest.approx(ts_ref, abs=1e-4)
    assert r.overshoot[0, 0] == pytest.approx(os_ref, abs=1e-3)


def test_the_unstable_side_of_the_boundary_is_unstable_everywhere():
    loop = closed_loop(SEED_NUM, SEED_DEN, 39.0, -6.805)
    assert not loop.stable and math.isnan(loop.stepinfo['SettlingTime'])
    assert not scan_gain_plane(SEED_NUM, SEED_DEN, [39.0], [-6.805]).stable[0, 0]


def test_closed_loop_cli_gives_the_formerly_refused_pair():
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    r = subprocess.run([sys.executable, '-m', 'flexcart_tools.cli', 'closed-loop', '--plant', 'seed', '--kp', '39',
                        '--kd', '-6.8', '--json'], capture_output=True, text=True, timeout=120, env=env, cwd=str(ROOT))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    loop = closed_loop(SEED_NUM, SEED_DEN, 39.0, -6.8, with_stepinfo=False)
    ts_ref, os_ref = _mp_reference(loop.num, loop.den)
    assert out['stable'] is True
    assert out['stepinfo']['SettlingTime'] == pytest.approx(ts_ref, abs=1e-4)
    assert out['stepinfo']['Overshoot'] == pytest.approx(os_ref, abs=1e-3)


# ------------------------------------------------------------------------------------------
# The rig's end stops, both of them
# ------------------------------------------------------------------------------------------

STOP = 0.814 / 2            # travel / 2 (Appendix A)
# Hand bound on one sample's motion: the no-load speed at the 5 V limit, V Kt r / (Ra B + Kt Kb r^2)
# with r = Ng/Rg and B = B1 + B2 + Bm r^2, is 0.62 m/s; the flexible mode can overshoot it, but
# not by a factor 3: 2 mm per 1 ms sample is more than the rig can move.
MAX_MOVE_PER_SAMPLE = 0.002


def _drive(rig, volts, steps):
    xs = [rig.state().position.copy()]
    held = []
    for _ in range(steps):
        rig.step(volts)
        s = rig.state()
        xs.append(s.position.copy())
        held.append(s.at_end_stop.copy())
    return np.array(xs), np.array(held)


@pytest.mark.parametrize('side', [+1.0, -1.0])
def test_a_cart_hitting_either_stop_stays_there(side):
    params = load_params()
    assert 0.5 * params.travel == STOP
    rig = Rig(params, initial_position=-0.25 * side)
    xs, held = _drive(rig, 5.0 * side, 3000)
    assert np.all(np.abs(xs) <= STOP)
    first = int(np.argmax(held[:, 0]))
    assert held[first, 0] and first > 0
    # From the hit on, cart 0 sits exactly on the stop on the side it was driven to.
    assert np.all(xs[first + 1:, 0] == side * STOP)
    assert xs[-1].tolist() == [side * STOP, side * STOP]
    assert np.all(np.abs(np.diff(xs, axis=0)) <= MAX_MOVE_PER_SAMPLE)


def test_no_sample_moves_a_cart_further_than_the_rig_can_under_bang_bang():
    rig = Rig(load_params())
    xs = [rig.state().position.copy()]
    for k in range(8000):
        rig.step(5.0 if k % 4000 < 1500 else -5.0)      # +5 V 1.5 s, -5 V 2.5 s, twice
        xs.append(rig.state().position.copy())
    xs = np.array(xs)
    assert xs.min() == -STOP and xs.max() == STOP        # both stops were hit
    assert np.all(np.abs(np.diff(xs, axis=0)) <= MAX_MOVE_PER_SAMPLE)
    # And nothing is ever on the wrong side of where it was driven: no teleport across the rig.
    assert np.all(np.abs(xs) <= STOP)
