"""Part 1 of the report, the open loop: each function returns a section's numbers and figures."""
from __future__ import annotations

import math

import numpy as np

from . import figures
from .context import ReportContext


def model_data(ctx: ReportContext) -> dict:
    from flexcart_core import model
    me, be, force = model.reflected_motor(ctx.params)
    num, den = ctx.g1
    return {'plant': ctx.plant, 'n_carts': ctx.params.n_carts, 'reflected_mass': me, 'reflected_friction': be,
            'force_per_ampere': force, 'g1': (num, den), 'g2': ctx.g2, 'params': ctx.params.as_dict()}


def poles_data(ctx: ReportContext) -> dict:
    from flexcart_core import model
    f = ctx.facts
    seed_poles = model.roots_of(model.SEED_G1_DEN) if ctx.params.n_carts == 2 and ctx.plant == 'derived' else None
    rows = []
    for k, r in enumerate(f['pole_details_G1']):
        rows.append({'pole': complex(*r['pole']), 'role': r['role'], 'in_g2': r['role'] != 'rigid-body',
                     'time_constant': r['time_constant'], 'natural_frequency': r['natural_frequency'],
                     'damping_ratio': r['damping_ratio'],
                     'seed_pole': None if seed_poles is None else complex(seed_poles[k])})
    poles = [complex(*p) for p in f['poles_G1']]
    zeros = [complex(*z) for z in f['zeros_G1']]
    return {'poles': rows, 'zeros': zeros, 'figures': [figures.Figure(
        'Pole-zero map of G1 and G2 (x: poles, o: zeros)', lambda: figures.pole_zero(poles, zeros))]}


def shape_data(ctx: ReportContext) -> dict:
    f = ctx.facts
    poles = [complex(*p) for p in f['poles_G2']]
    fast = min(poles, key=lambda p: p.real)
    oscillatory = [{'pole': p, 'damping_ratio': -p.real / abs(p), 'frequency': p.imag, 'hz': p.imag / 2 / math.pi,
                    'time_constant': 1 / abs(p.real)} for p in poles if p.imag > 0]
    real_slow = [{'pole': p, 'time_constant': 1 / abs(p.real)} for p in poles if p.imag == 0 and p != fast]
    return {'dc_gain': f['G2_dc_gain'], 'fast': {'pole': fast, 'time_constant': 1 / abs(fast.real)},
            'real_slow': real_slow, 'oscillatory': oscillatory}


def step_modes(num, den) -> list[dict]:
    """The modes of the unit step response of num/den (den without a pole at 0): for each pole
    (conjugate pairs once), its relative amplitude |coefficient|/|final value| and the time its
    term needs to stay below 2 % of the final value, ln(amplitude/0.02)/|Re p| (s)."""
    from scipy import signal
    r, p, _ = signal.residue(num, np.polymul(den, [1.0, 0.0]))
    final = float(num[-1] / den[-1])
    modes = []
    for ri, pi in zip(r, p):
        if abs(pi) < 1e-9 * max(1.0, np.max(np.abs(p))) or pi.imag < 0:
            continue
        amplitude = (2.0 if pi.imag > 0 else 1.0) * abs(ri) / abs(final)
        below = math.log(amplitude / 0.02) / abs(pi.real) if amplitude > 0.02 else 0.0
        modes.append({'pole': complex(pi), 'amplitude': amplitude, 'time_constant': 1.0 / abs(pi.real),
                      'time_below_2pct': below})
    return sorted(modes, key=lambda m: -m['time_below_2pct'])


def stepinfo_data(ctx: ReportContext) -> dict:
    f = ctx.facts
    d = f['dominant_pole']
    modes = step_modes(*ctx.g2)
    return {'stepinfo': dict(f['G2_stepinfo']), 'dominant_pole': complex(*d['pole']),
            'dominant_time_constant': d['time_constant'], 'dominant_4_over_re': d['settling_time_2pct_estimate'],
            'modes': modes, 'setter': modes[0]}


def velocity_step_responses(params, g2, t_end: float = 2.0, n: int = 2001) -> dict:
    """Unit-volt velocity step of the passive cart three ways (m/s): analytic (partial fractions),
    numerical integration of the state-space model (scipy Radau), and the discrete rig (1 kHz,
    exact ZOH, 12-bit D/A), the latter scaled to 1 V by the voltage the D/A actually applied."""
    from scipy import signal
    from scipy.integrate import solve_ivp
    from flexcart_core import model
    from flexcart_core.rig import Rig
    num, den = g2
    t = np.linspace(0.0, t_end, n)
    # Analytic: Y(s) = G2(s)/s = sum r_i/(s - p_i) -> y(t) = sum r_i exp(p_i t).
    r, p, _ = signal.residue(num, np.polymul(den, [1.0, 0.0]))
    analytic = np.real(sum(ri * np.exp(pi * t) for ri, pi in zip(r, p)))
    A, B = model.plant_matrices(params)
    nc = params.n_carts
    sol = solve_ivp(lambda _t, x: A @ x + B[:, 0], (0.0, t_end), np.zeros(A.shape[0]), method='Radau',
                    t_eval=t, rtol=1e-10, atol=1e-12, jac=lambda _t, x: A)
    rig = Rig(params, dt=0.001, initial_position=-0.45 * params.travel)
    tr, vr, applied = [0.0], [0.0], None
    for _ in range(int(round(t_end / rig.dt))):
        rig.step(1.0)
        st = rig.state()
        applied = st.voltage
        if st.at_end_stop.any():
            break
        tr.append(st.time)
        vr.append(st.velocity[-1])
    return {'t': t, 'analytic': analytic, 'simulated': sol.y[2 * nc - 1],
            'rig': (np.array(tr), np.array(vr) / applied, applied)}


def simulation_data(ctx: ReportContext) -> dict:
    """Q3 on the physical model of the parameters (what the simulations integrate)."""
    from flexcart_core.stepinfo import lti_stepinfo
    num, den = ctx.physical_g1
    resp = velocity_step_responses(ctx.params, (num, den[:-1]))
    t, ya, ys = resp['t'], resp['analytic'], resp['simulated']
    tr, vr, applied = resp['rig']
    settling = lti_stepinfo(num, den[:-1])['SettlingTime']
    final = float(num[-1] / den[-2])
    window = float(min(t[-1], max(0.2, 1.5 * settling))) if math.isfinite(settling) else float(t[-1])
    return {'max_difference': float(np.max(np.abs(ys - ya))), 'final_value': final, 'settling_time': settling,
            'rig_max_difference': float(np.max(np.abs(vr - np.interp(tr, t, ya)))), 'rig_duration': float(tr[-1]),
            'rig_applied_voltage': applied, 'window': window, 'duration': float(t[-1]),
            'figures': [figures.Figure('Passive-cart velocity for a 1 V step: the transient (left) and the whole run',
                                       lambda: figures.velocity_step(t, ya, ys, resp['rig'], settling, final, window))]}


def energy_data(ctx: ReportContext) -> dict:
    f = ctx.facts
    e = f['energy']
    rows = [{'pole': complex(*r['pole']), 'role': r['role'],
             'decay_rate': None if r['role'] == 'rigid-body' else 2 * r['pole'][0]} for r in f['pole_details_G1']]
    return {'rows': rows, 'dissipative_except_rigid_body': e['dissipative_except_rigid_body'],
            'unstable_poles': e['unstable_poles']}


def bonus_data(ctx: ReportContext) -> dict:
    from flexcart_core import model, symbolic
    from . import mathml
    p = ctx.params
    out = {'n_carts': p.n_carts, 'symbolic': None, 'seed': None}
    if p.n_carts <= 3:
        num_s, den_s = symbolic.numeric_coefficients(p)
        num, den = ctx.physical_g1
        agreement = max(np.max(np.abs(np.array(num_s) / num - 1)), np.max(np.abs(np.array(den_s[:-1]) / den[:-1] - 1)))
        formula = mathml.symbolic_g1(p.n_carts)
        nb, na = len(num_s) - 1, len(den_s) - 1
        values = {f'b{nb - i}': v for i, v in enumerate(num_s)}
        values.update({f'a{na - i}': v for i, v in enumerate(den_s)})
        out['symbolic'] = {'agreement': float(agreement), 'g1_mathml': formula['g1'],
                           'coefficients': [(name, m, values[name]) for name, m in formula['coefficients']]}
    if p.n_carts == 2:
        cmp = model.seed_comparison(p)
        table = model.seed_interpretation_table(p)
        out['seed'] = {'max_rel_error': cmp['max_rel_error'], 'coefficients': cmp['coefficients'],
                       'interpretations': table, 'best': table[0]}
    return out
