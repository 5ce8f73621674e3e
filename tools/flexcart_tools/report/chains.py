"""Q5 (longer chains) and the ladder of fidelity: each function returns a section's numbers and figures."""
from __future__ import annotations

import numpy as np

from flexcart_core.pd import controller_coefficients

from ..plots.ladder import ladder_png
from . import figures
from .context import ReportContext, SectionSkipped


def _case(c, npts: int) -> dict:
    values = sorted(set(round(float(z.real), 9) for z in c.zeros))
    return {
        'n_carts': c.n_carts, 'order': c.order, 'numerator_degree': c.numerator_degree,
        'relative_degree': c.relative_degree, 'integrators': c.integrators, 'armature_pole': complex(c.armature_pole),
        'back_emf_pole': c.back_emf_pole, 'spring_modes': list(c.spring_modes),
        'dominant_pole': complex(c.dominant_pole['pole']), 'dominant_4_over_re': c.dominant_pole['settling_time_2pct'],
        'zeros': [(v, sum(round(float(z.real), 9) == v for z in c.zeros)) for v in values],
        'gd0': float(c.den[-1]), 'gn0': float(c.num[-1]), 'g2_dc_gain': c.g2_dc_gain, 'w180': c.w180,
        'p_gain_limit': c.p_gain_limit, 'points': npts,
        'stable_count': c.stable_count, 'stable_kp_range': c.stable_ranges[0], 'stable_kd_range': c.stable_ranges[1],
        'sse_max_abs': c.sse_max_abs, 'feasible_count': c.feasible_count,
        'feasible_kp_range': c.feasible_ranges[0], 'feasible_kd_range': c.feasible_ranges[1],
        'best': c.best, 'approach': dict(c.approach),
    }


def chains_data(ctx: ReportContext) -> dict:
    from flexcart_core import model
    study = ctx.chain_study()
    cases = study.cases
    first = cases[0].scan
    npts = int(first.stable.size)
    kp_all = first.kp_values[np.any(np.logical_or.reduce([c.scan.stable for c in cases]), axis=1)]
    window = None
    if kp_all.size:
        span, dkp = kp_all.max() - kp_all.min(), (first.kp_values[1] - first.kp_values[0]) / 2
        window = (kp_all.min() - 0.08 * span - dkp, kp_all.max() + 0.08 * span + dkp)
    last = cases[-1].params
    _, b_motor, force = model.reflected_motor(last)
    zero_values = {round(float(q.real), 9) for c in cases for q in c.zeros}
    arm = [c.armature_pole.real for c in cases]
    region_cases = [(c.n_carts, c.scan, c.best) for c in cases]
    pz_cases = [(c.n_carts, np.asarray(c.poles), np.asarray(c.zeros), c.armature_pole) for c in cases]
    return {
        'cases': [_case(c, npts) for c in cases],
        'grid': {'kp': {'min': float(first.kp_values[0]), 'max': float(first.kp_values[-1]), 'n': int(first.kp_values.size)},
                 'kd': {'min': float(first.kd_values[0]), 'max': float(first.kd_values[-1]), 'n': int(first.kd_values.size)},
                 'points': npts, 'kp_step': float(first.kp_values[1] - first.kp_values[0]),
                 'kd_step': float(first.kd_values[1] - first.kd_values[0])},
        'form': study.form, 'tau': ctx.tau,
        'last_cart': {'mass': last.masses[-1], 'stiffness': last.spring_stiffness[-1], 'damping': last.spring_damping[-1],
                      'friction': last.cart_friction[-1]},
        'armature_mean': float(np.mean(arm)), 'armature_spread': float((max(arm) - min(arm)) / abs(np.mean(arm))),
        'ra_over_la': -last.armature_resistance / last.armature_inductance,
        'back_emf': last.gear_ratio * last.backemf_constant / last.pinion_radius * force,
        'ra_bm': last.armature_resistance * b_motor, 'ra_b': last.armature_resistance * last.cart_friction[-1],
        'zeros_repeat_coupling': all(c.zeros.size == c.n_carts - 1 for c in cases) and len(zero_values) == 1,
        'nested_stable': bool(study.nested_stable) and all(x[2] for x in study.nested_stable),
        'common_feasible_count': study.common_feasible_count,
        'reference_gains': study.reference_gains, 'reference_results': list(study.reference_results),
        'figures': [
            figures.Figure('Stable and feasible regions of the PD on the last cart, side by side (Kp axis cropped '
                           'to where any chain is stable)',
                           lambda: figures.chain_regions(region_cases, first.stable, first.kp_values,
                                                         first.kd_values, window)),
            figures.Figure('Open-loop pole-zero maps of G1 = X_last/Va for each chain length (x: poles, o: zeros)',
                           lambda: figures.chain_pole_zero(pz_cases))],
    }


LADDER_REMEDY = {'derivative_on': 'measurement', 'rate_limit': 0.2, 'prefilter_tau': None}


def ladder_data(ctx: ReportContext) -> dict:
    """The same steps through the rungs of `flexcart ladder`; graph rungs as ctx.cache['ladder_graph']."""
    from ..graph.ladder_graph import run_ladder
    kp, kd, how = ctx.chosen_gains()
    graph = ctx.cache.get('ladder_graph', 'none')
    rungs = run_ladder(ctx.params, kp, kd, setpoints=ctx.cache.get('ladder_steps', (0.01, 0.1)), duration=6.0,
                       tau=ctx.tau, pd_form=ctx.form, graph=graph, remedy=LADDER_REMEDY)
    rows, not_run = [], sorted({(g.number, g.name) for g in rungs if g.status == 'not run'})
    for g in rungs:
        if g.status == 'not run':
            continue
        r = g.row()
        rows.append({'variant': g.variant, 'step': g.setpoint, 'rung': g.number, 'name': g.name, 'status': g.status,
                     'note': g.note, 'stepinfo': r.get('stepinfo') or {}, 'sse': r.get('sse'),
                     'peak_command': r.get('peak_command'), 'peak_current': r.get('peak_current')})
    figs = []
    for variant in ('as designed', 'remedy'):
        runs = [(g.number, g.name, g.setpoint, g.result) for g in rungs if g.variant == variant and g.result is not None]
        if not runs:
            continue
        cap = f'Ladder overlay, {variant}: passive-cart position, motor voltage, current per rung'
        figs.append(figures.Figure(cap, lambda runs=runs, v=variant: ladder_png(runs, v, full=False)))
        figs.append(figures.Figure(cap + ' (the whole run)', lambda runs=runs, v=variant: ladder_png(runs, v, full=True),
                                   collapsed=f'the whole {rungs[0].result.t[-1]:g} s run, {variant}'))
    if not rows:
        raise SectionSkipped('no rung of the ladder ran')
    return {'kp': kp, 'kd': kd, 'how': how, 'tau': ctx.tau, 'form': ctx.form, 'graph': graph,
            'kick': initial_command_per_metre(kp, kd, ctx.tau, ctx.form),
            'rows': rows, 'not_run': not_run, 'remedy': LADDER_REMEDY, 'figures': figs}



def initial_command_per_metre(kp: float, kd: float, tau: float, form: str) -> float:
    """The PD's answer at the instant of a unit step on the error (V/m): its high-frequency gain,
    the ratio of the s coefficients of C(s) (Kp + Kd/tau, or Kd/tau for filtered-pd)."""
    num, den = controller_coefficients(kp, kd, tau, form)
    return float(num[0] / den[0])
