"""Part 2 of the report, the PD closed loop: each function returns a section's numbers and figures.

Every count, range and best pair of the gain plane is read from `ScanResult.summary()`, the dict
`flexcart scan --json` prints, so the page and the command agree by construction."""
from __future__ import annotations

import math

import numpy as np

from ..plots.signals import transient_and_run_png
from ..plots.style import MODEL
from . import figures
from .context import ReportContext, SectionSkipped


def _grid(summary: dict) -> dict:
    g = summary['grid']
    kp, kd = g['kp'], g['kd']
    return {'kp': kp, 'kd': kd, 'points': g['points'],
            'kp_step': (kp['max'] - kp['min']) / (kp['n'] - 1) if kp['n'] > 1 else 0.0,
            'kd_step': (kd['max'] - kd['min']) / (kd['n'] - 1) if kd['n'] > 1 else 0.0}


def region_ranges(mask: np.ndarray, r) -> tuple[dict | None, dict | None]:
    """({'min','max'} of Kp, of Kd) over the grid points of `mask`, or (None, None)."""
    if not mask.any():
        return None, None
    i, j = np.nonzero(mask)
    return ({'min': float(r.kp_values[i].min()), 'max': float(r.kp_values[i].max())},
            {'min': float(r.kd_values[j].min()), 'max': float(r.kd_values[j].max())})


def closed_loop_data(ctx: ReportContext) -> dict:
    from flexcart_core.pd import controller_coefficients
    kp, kd, how = ctx.chosen_gains()
    cl = ctx.closed_loop(kp, kd)
    cn, cd = controller_coefficients(kp, kd, ctx.tau, ctx.form)
    poles = sorted(cl.poles, key=lambda p: (-p.real, -p.imag))
    return {'kp': kp, 'kd': kd, 'how': how, 'form': ctx.form, 'tau': ctx.tau, 'plant': ctx.plant,
            'cn': np.asarray(cn, float), 'cd': np.asarray(cd, float), 'num': np.asarray(cl.num, float),
            'den': np.asarray(cl.den, float), 'stable': bool(cl.stable),
            'poles': [{'pole': complex(p), 'time_constant': 1 / abs(p.real) if p.real != 0 else math.inf,
                       'magnitude': abs(p), 'damping_ratio': -p.real / abs(p) if p != 0 else None} for p in poles]}


def stability_data(ctx: ReportContext) -> dict:
    r, summary = ctx.scan(), ctx.scan_summary()
    kp_range, kd_range = region_ranges(r.stable, r)
    count, points = summary['stable_count'], summary['grid']['points']
    code = figures.region_code(r.stable, r.feasible, r.settling_time, r.overshoot, ['unstable', 'stable'])
    title = f'Closed-loop stability: {count} of {points} points stable'
    return {'grid': _grid(summary), 'form': summary['pd_form'], 'tau': summary['tau'], 'plant': ctx.plant,
            'stable_count': count, 'points': points, 'stable_kp_range': kp_range, 'stable_kd_range': kd_range,
            'figures': [figures.Figure(title, lambda: figures.gain_map(r.kp_values, r.kd_values, code,
                                                                       ['unstable', 'stable'], title))]}


SETTLING_CLIP, OVERSHOOT_CLIP = 20.0, 100.0


def surfaces_data(ctx: ReportContext) -> dict:
    r = ctx.scan()
    ts = np.where(r.stable, r.settling_time, np.nan)
    os_ = np.where(r.stable, r.overshoot, np.nan)
    out = {'grid': _grid(ctx.scan_summary()), 'fallback_points': ctx.scan_summary()['fallback_points'],
           'settling_clip': SETTLING_CLIP, 'overshoot_clip': OVERSHOOT_CLIP, 'settling': None, 'overshoot': None}
    if np.isfinite(ts).any():
        i, j = np.unravel_index(int(np.nanargmin(ts)), ts.shape)
        out['settling'] = {'min': float(np.nanmin(ts)), 'max': float(np.nanmax(ts)),
                           'argmin': (float(r.kp_values[i]), float(r.kd_values[j]))}
        out['overshoot'] = {'min': float(np.nanmin(os_)), 'max': float(np.nanmax(os_))}
    from flexcart_core.spec import SPEC_OVERSHOOT, SPEC_SETTLING_TIME
    cap_ts = (f'Settling time (2 % band) over the stable region, clipped at {SETTLING_CLIP:g} s; red on the floor: '
              f'the {SPEC_SETTLING_TIME:g} s requirement')
    cap_os = (f'Overshoot over the stable region, clipped at {OVERSHOOT_CLIP:g} %; red on the floor: the '
              f'{SPEC_OVERSHOOT:g} % requirement')
    out['figures'] = [
        figures.Figure(cap_ts, lambda: figures.surface(r.kp_values, r.kd_values, r.settling_time, r.stable,
                                                       'settling time (s)', cap_ts, SETTLING_CLIP,
                                                       SPEC_SETTLING_TIME, log=True)),
        figures.Figure(cap_os, lambda: figures.surface(r.kp_values, r.kd_values, r.overshoot, r.stable,
                                                       'overshoot (%)', cap_os, OVERSHOOT_CLIP,
                                                       SPEC_OVERSHOOT, azim=35.0))]
    return out


def sse_data(ctx: ReportContext) -> dict:
    kp, kd, _ = ctx.chosen_gains()
    cl = ctx.closed_loop(kp, kd)
    gn, gd = ctx.g1
    return {'kp': kp, 'gd0': float(gd[-1]), 'gn0': float(gn[-1]), 'stable': bool(cl.stable),
            'sse': float(cl.sse) if cl.stable else None}


def feasible_data(ctx: ReportContext) -> dict:
    r, summary = ctx.scan(), ctx.scan_summary()
    regions = ['unstable', 'slow', 'overshoot', 'feasible']
    code = figures.region_code(r.stable, r.feasible, r.settling_time, r.overshoot, regions)
    best = summary['best_feasible']
    try:
        kp, kd, _ = ctx.chosen_gains()
        chosen = {'kp': kp, 'kd': kd}
    except SectionSkipped:
        chosen = None
    marks = []
    if chosen is not None:
        marks.append((chosen['kp'], chosen['kd'], 'r*', f'chosen: Kp = {chosen["kp"]:g} V/m, Kd = {chosen["kd"]:g} V s/m'))
    if best is not None and (chosen is None or (best['kp'], best['kd']) != (chosen['kp'], chosen['kd'])):
        marks.append((best['kp'], best['kd'], 'wD', f'shortest settling: Kp = {best["kp"]:g}, Kd = {best["kd"]:g}'))
    title = f'Feasible region: {summary["feasible_count"]} of {summary["grid"]["points"]} points'
    return {'grid': _grid(summary), 'points': summary['grid']['points'], 'plant': ctx.plant,
            'feasible_count': summary['feasible_count'], 'stable_count': summary['stable_count'],
            'slow_count': int(np.sum(code == 1)), 'overshoot_count': int(np.sum(code == 2)),
            'feasible_kp_range': summary['feasible_kp_range'], 'feasible_kd_range': summary['feasible_kd_range'],
            'best_feasible': best, 'chosen': chosen,
            'figures': [figures.Figure(title, lambda: figures.gain_map(r.kp_values, r.kd_values, code, regions,
                                                                       title, marks))]}


def _spec(info: dict, sse: float) -> dict:
    from flexcart_core.spec import SPEC_OVERSHOOT, SPEC_SETTLING_TIME, SPEC_SSE
    ts, os_ = info['SettlingTime'], info['Overshoot']
    ok = {'settling_time': math.isfinite(ts) and ts < SPEC_SETTLING_TIME,
          'overshoot': math.isfinite(os_) and os_ < SPEC_OVERSHOOT,
          'sse': math.isfinite(sse) and abs(sse) < SPEC_SSE}
    return {'settling_time': ts, 'overshoot': os_, 'sse': sse, 'meets': ok, 'all': all(ok.values())}


def simulation_data(ctx: ReportContext) -> dict:
    kp, kd, how = ctx.chosen_gains()
    cl = ctx.closed_loop(kp, kd)
    sims = ctx.simulations(kp, kd)
    lin, rig = sims['linear'], sims['rig']
    return {'kp': kp, 'kd': kd, 'how': how, 'form': ctx.form, 'tau': ctx.tau, 'step': ctx.step_size,
            'duration': float(lin.t[-1]),
            'rows': [('closed-loop TF (exact stepinfo, final value theorem)',
                      _spec(cl.stepinfo, cl.sse if cl.stable else math.nan)),
                     (f'linear loop simulation (continuous PD, no saturation), {ctx.step_size:g} m step',
                      _spec(lin.stepinfo(), lin.sse)),
                     ('rig simulation (500 Hz discrete PD, 12-bit D/A, \u00b15 V clamp, encoder counts)',
                      _spec(rig.stepinfo(), rig.sse))],
            'rig': {'saturated': bool(rig.saturated), 'peak_command': rig.peak_command,
                    'voltage_limit': rig.voltage_limit, 'over_current': bool(rig.over_current),
                    'peak_current': rig.peak_current, 'max_current': rig.max_current,
                    'reached_end_stop': bool(rig.reached_end_stop)}}


def signals_data(ctx: ReportContext) -> dict:
    kp, kd, _ = ctx.chosen_gains()
    sims = ctx.simulations(kp, kd)
    rows = []
    for name, r in (('linear loop', sims['linear']), ('rig', sims['rig'])):
        energy = float(np.sum(0.5 * (r.power[1:] + r.power[:-1]) * np.diff(r.t)))
        rows.append({'model': name, 'peak_voltage': r.peak_voltage, 'peak_current': r.peak_current,
                     'peak_power': r.peak_power, 'energy': energy})
    figs = []
    for key, name in (('rig', 'Rig simulation'), ('linear', 'Linear loop')):
        title = f'{name}: Kp = {kp:g} V/m, Kd = {kd:g} V s/m, {ctx.step_size:g} m step'
        figs.append(figures.Figure(title, lambda res=sims[key], title=title, key=key:
                                   transient_and_run_png(res, title, MODEL[key])))
    return {'voltage_limit': ctx.params.voltage_limit, 'rows': rows, 'figures': figs}
