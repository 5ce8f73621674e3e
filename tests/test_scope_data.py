"""The scope's pure part (flexcart_tools.scope.data): decimation, live stepinfo, notes.

Expectations are derived by hand: a first-order step y = r (1 - e^(-t/T)) has RiseTime
T ln 9 and SettlingTime (2 % band) T ln 50, no overshoot; a second-order step with damping
zeta overshoots by 100 exp(-pi zeta / sqrt(1 - zeta^2)) %.
"""
import math
import sys

import numpy as np
import pytest

from flexcart_tools.scope.data import Decimator, LiveStep, Limits, ScopeData

RES = 2.275e-5


def test_scope_data_imports_no_rclpy():
    import subprocess
    code = 'import sys, flexcart_tools.scope.data; sys.exit(1 if "rclpy" in sys.modules else 0)'
    assert subprocess.run([sys.executable, '-c', code]).returncode == 0


def test_decimator_forwards_the_first_sample_of_each_period_at_once():
    d = Decimator(0.01)
    out = [d.add(k / 1000, (k,)) for k in range(100)]
    kept = [p for p in out if p is not None]
    assert [p[1][0] for p in kept] == list(range(0, 100, 10))
    assert d.add(0.0005, (1,)) is None          # out of order: dropped
    with pytest.raises(ValueError):
        Decimator(0.0)


def first_order(T, r, n=4000, dt=1e-3):
    t = np.arange(n) * dt
    return t, r * (1 - np.exp(-t / T))


def test_live_step_of_a_first_order_response_matches_the_analytic_figures():
    T, r = 0.2, 0.01
    t, y = first_order(T, r)
    step = LiveStep()
    step.start(0.0, 0.0, r)
    for ti, yi in zip(t, y):
        step.add(ti, yi)
    info = step.info()
    si = info['stepinfo']
    # The final value is the mean of the last 1 % (e^-20 away from r): negligible here.
    assert si['RiseTime'] == pytest.approx(T * math.log(9), abs=2e-3)
    assert si['SettlingTime'] == pytest.approx(T * math.log(50), abs=2e-3)
    assert si['Overshoot'] == pytest.approx(0.0, abs=1e-6)
    assert abs(info['sse']) < 1e-6
    assert info['settled'] and info['spec_met']


def test_live_step_figures_are_computed_once_per_new_sample_and_hold_for_a_ten_minute_step(monkeypatch):
    # The page asks 5 times a second; between two samples the figures cannot change, so they are
    # not computed again (before, every call converted and scanned every sample since the step:
    # 45-84 ms after 10 min at 1 kHz). The figures of a step at the 10 min cap are the analytic ones.
    import flexcart_tools.scope.data as scope_data
    calls = []
    real = scope_data.sampled_stepinfo
    monkeypatch.setattr(scope_data, 'sampled_stepinfo', lambda *a, **kw: calls.append(1) or real(*a, **kw))
    T, r = 0.2, 0.01
    t, y = first_order(T, r, n=scope_data.MAX_STEP_SAMPLES + 1000)
    step = LiveStep()
    step.start(0.0, 0.0, r)
    for tk, yk in zip(t[:4000].tolist(), y[:4000].tolist()):
        step.add(tk, yk)
    first = step.info()
    assert step.info() == first and len(calls) == 1
    for tk, yk in zip(t[4000:].tolist(), y[4000:].tolist()):
        step.add(tk, yk)
    info = step.info()
    assert len(calls) == 2 and info['samples'] == scope_data.MAX_STEP_SAMPLES   # the cap: 10 min
    assert info['elapsed'] == pytest.approx((scope_data.MAX_STEP_SAMPLES - 1) * 1e-3)
    assert info['stepinfo']['RiseTime'] == pytest.approx(T * math.log(9), abs=2e-6)
    assert info['stepinfo']['SettlingTime'] == pytest.approx(T * math.log(50), abs=2e-6)
    assert info['stepinfo']['Overshoot'] == 0.0 and info['settled'] and info['spec_met']
    step.add(t[-1] + 1.0, r)                    # past the cap: not added, nothing to compute
    assert step.info() is info and len(calls) == 2


def test_live_step_is_provisional_until_it_has_settled_and_updates_as_it_settles():
    T, r = 0.2, 0.01
    t, y = first_order(T, r)
    step = LiveStep()
    step.start(0.0, 0.0, r)
    for ti, yi in zip(t[:400], y[:400]):      # 0.4 s: still rising, far from settled
        step.add(ti, yi)
    early = step.info()
    assert not early['settled']
    for ti, yi in zip(t[400:], y[400:]):
        step.add(ti, yi)
    late = step.info()
    assert late['settled'] and late['stepinfo']['SettlingTime'] != early['stepinfo']['SettlingTime']


def test_live_step_overshoot_of_an_underdamped_response_fails_the_spec():
    zeta, wn, r = 0.5, 20.0, 0.02
    t = np.arange(5000) * 1e-3
    wd = wn * math.sqrt(1 - zeta ** 2)
    phi = math.acos(zeta)
    y = r * (1 - np.exp(-zeta * wn * t) * np.sin(wd * t + phi) / math.sqrt(1 - zeta ** 2))
    step = LiveStep()
    step.start(0.0, 0.0, r)
    for ti, yi in zip(t, y):
        step.add(ti, yi)
    info = step.info()
    expected = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2))   # 16.3 %
    assert info['stepinfo']['Overshoot'] == pytest.approx(expected, abs=0.05)
    assert info['meets_spec'] == {'settling': True, 'overshoot': False, 'sse': True}
    assert not info['spec_met']


def feed(data, k0, k1, counts_of, state=None):
    for k in range(k0, k1):
        data.on_encoder(k, 100.0 + k / 1000, [counts_of(k), counts_of(k)])
        c, v, i, stop = state(k) if state else (0.0, 0.0, 0.0, False)
        data.on_state(k, 100.0 + k / 1000, c, v, i, stop)


def test_the_run_step_starts_at_sample_zero_from_the_start_up_position():
    data = ScopeData(limits=Limits(encoder_resolution=RES))
    data.set_setpoint(0.01)                      # read back before the plant runs
    feed(data, 0, 3000, lambda k: int(min(k, 440)))
    info = data.step_info()
    assert info['t0'] == 0.0 and info['from'] == 0.0 and info['to'] == 0.01


def test_a_setpoint_change_learnt_late_starts_the_step_at_its_time_from_the_position_then():
    data = ScopeData(limits=Limits(encoder_resolution=RES))
    data.set_setpoint(0.01)
    feed(data, 0, 2000, lambda k: 100)          # at 100 counts until t = 2 s
    # The change happened at t = 1.5 s but is learnt at t = 2 s (an event arriving late):
    data.set_setpoint(0.02, t_change=1.5)
    info = data.step_info()
    assert info['t0'] == 1.5 and info['from'] == pytest.approx(100 * RES) and info['to'] == 0.02
    assert info['samples'] == 500                # samples 1500..1999 taken back from the buffer
    # The trace's setpoint column follows the change at its time, not when it was learnt.
    cols, _ = data.points_since('positions', 0)
    sp = dict(zip(np.round(cols['t'], 3), cols['setpoint']))
    assert sp[1.49] == 0.01 and sp[1.99] == 0.01  # emitted before the change was known
    feed(data, 2000, 2100, lambda k: 100)
    cols, _ = data.points_since('positions', 0)
    assert dict(zip(np.round(cols['t'], 3), cols['setpoint']))[2.0] == 0.02


def test_every_reader_gets_every_point_with_its_own_cursor():
    data = ScopeData()
    feed(data, 0, 1000, lambda k: k)
    a, ca = data.points_since('positions', 0)
    b, cb = data.points_since('positions', 0)
    assert a == b and len(a['t']) == 100 and ca == cb == 100
    feed(data, 1000, 1100, lambda k: k)
    a2, _ = data.points_since('positions', ca)
    assert a2['t'] == pytest.approx([1.0 + 0.01 * i for i in range(10)])
    assert a2['passive'] == pytest.approx([(1000 + 10 * i) * data.limits.encoder_resolution for i in range(10)])


def test_a_page_trace_ends_with_the_newest_sample_and_stays_in_order():
    # 1 kHz samples, one decimated point per 10 ms (the first of each bucket). Before, a page got
    # only those: the trace ended up to 9 samples (9 ms) behind the rig.
    data = ScopeData(limits=Limits(encoder_resolution=RES))
    data.set_setpoint(0.01)
    feed(data, 0, 17, lambda k: k, lambda k: (k / 100, k / 200, k / 1000, False))
    pos, cur = data.page_points('positions')
    assert pos['t'] == pytest.approx([0.0, 0.010, 0.016])       # buckets 0 and 10, then sample 16
    assert pos['passive'][-1] == pytest.approx(16 * RES) and pos['wall'][-1] == pytest.approx(100.016)
    assert pos['setpoint'] == [0.01, 0.01, 0.01]
    el, ecur = data.page_points('electric')
    assert el['t'] == pytest.approx([0.0, 0.010, 0.016]) and el['commanded'][-1] == pytest.approx(0.16)
    assert el['voltage'][-1] == pytest.approx(0.08) and el['current'][-1] == pytest.approx(0.016)
    feed(data, 17, 35, lambda k: k)
    pos, cur = data.page_points('positions', cur)
    assert pos['t'] == pytest.approx([0.020, 0.030, 0.034])
    assert data.page_points('positions', cur)[0]['t'] == []     # nothing new: nothing twice
    feed(data, 35, 37, lambda k: k)                             # no new bucket: the newest only
    pos, cur = data.page_points('positions', cur)
    assert pos['t'] == pytest.approx([0.036])
    feed(data, 37, 41, lambda k: k)                             # sample 40 opens a bucket: once
    pos, cur = data.page_points('positions', cur)
    assert pos['t'] == pytest.approx([0.040])
    # The decimated history (what a page opened later starts from) has no newest-sample points.
    assert data.points_since('positions', 0)[0]['t'] == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04])
    # A new plant run: its points are newer than nothing, though their run time starts again.
    feed(data, 0, 5, lambda k: 0)
    pos, cur = data.page_points('positions', cur)
    assert pos['t'] == pytest.approx([0.0, 0.004])
    # A page opened now gets the kept points and the newest sample.
    assert data.page_points('positions')[0]['t'] == pytest.approx([0.0, 0.004])


def test_notes_report_saturation_over_current_and_end_stops_seen_in_any_sample():
    data = ScopeData(window=10.0)

    def state(k):   # one 1 ms saturation at k = 1005 (between two decimated points), a stop at 1500
        return ((5.0 if k == 1005 else 1.0), (5.0 if k == 1005 else 1.0), (1.3 if k == 1005 else 0.2),
                k == 1500)
    feed(data, 0, 2000, lambda k: 0, state)
    notes = data.notes()
    assert any('saturates' in n and '1.0 s' in n for n in notes)
    assert any('1 A' in n for n in notes)
    assert any('end stop' in n and '1.5 s' in n for n in notes)
    feed(data, 2000, 13000, lambda k: 0)         # 11 s later: out of the 10 s window
    assert data.notes() == []


def test_a_new_plant_run_resets_the_scope():
    data = ScopeData()
    data.set_setpoint(0.01)
    feed(data, 0, 1000, lambda k: 10)
    assert data.resets == 0
    feed(data, 0, 10, lambda k: 0)
    assert data.resets == 1 and data.step_info()['t0'] == 0.0 and data.step_info()['samples'] == 10


def test_a_new_run_whose_first_samples_were_lost_still_resets_the_scope():
    """Samples come best effort: a scope left running across two runs that missed the new run's
    sample 0 kept the old run's traces and dropped the new run's samples as out of order until
    they passed the old run's end (seen: "run time 18.00 s" 6 s into a run)."""
    data = ScopeData()
    data.set_setpoint(0.01)
    feed(data, 0, 4000, lambda k: 10)
    feed(data, 3, 13, lambda k: 0)                  # samples 0-2 of the new run lost
    assert data.resets == 1 and data.latest_t == 0.012
    info = data.step_info()
    assert info['t0'] == 0.0 and info['samples'] == 10     # the run's own step, from t = 0
    feed(data, 13, 14, lambda k: 0)
    feed(data, 13, 14, lambda k: 0)                 # a re-published latest sample is no new run
    assert data.resets == 1
