"""HTML of the Part 1 sections, from their data dicts (part1.py)."""
from __future__ import annotations

from . import mathml as m
from .html import esc, figures, fmt, table


def coefficient_table(num, den, num_letter: str = 'b', den_letter: str = 'a', names=None) -> str:
    bn, an = names or m.coefficient_names(num, den, num_letter, den_letter)
    rows = [[m.inline(m.symbol(n)), fmt(v, 9)] for n, v in zip(bn + an, list(num) + list(den)) if n]
    return table(['coefficient', 'value'], rows, 'num coef')


def tf_block(name: str, sub: str, num, den, unit: str, names=None) -> str:
    """A transfer function in named coefficients with their values beside it, and in numbers."""
    return ('<div class="tf"><div>'
            + m.block(m.lhs(name, sub), m.general_tf(num, den, names=names)) + m.block(m.lhs(name, sub), m.tf(num, den))
            + f'<p class="unit">{unit}</p></div>' + coefficient_table(num, den, names=names) + '</div>')


def model(d: dict) -> str:
    num, den = d['g1']
    n = d['n_carts']
    bn, an = m.coefficient_names(num, den)
    source = ('Derived from the equations of motion' if d['plant'] == 'derived' else
              'The seed&rsquo;s printed G1 (--plant seed); the reflected quantities below are from the parameters. '
              'Derivation')
    rows = [[esc(k), esc(v)] for k, v in d['params'].items()]
    return (f'<p>{source} (armature KVL, back-EMF, rotor moments, both carts, rolling contact x1 = rg&theta;g). '
            f'Eliminating the rack force puts the reflected rotor inertia Jm N&sup2;/rg&sup2; = '
            f'{fmt(d["reflected_mass"])} kg and friction Bm N&sup2;/rg&sup2; = {fmt(d["reflected_friction"])} '
            f'N&middot;s/m on the active cart; the motor pushes N Kt/rg = {fmt(d["force_per_ampere"])} N per ampere.</p>'
            f'<p><b>G1(s) = X{n}(s)/Va(s)</b> (m/V):</p>' + tf_block('G', '1', num, den, 'm/V')
            + '<p><b>G2(s) = s G1(s)</b> ((m/s)/V): the same numerator and coefficients, one power of s less:</p>'
            + tf_block('G', '2', num, den[:-1], '(m/s)/V', names=(bn, an[:-1]))
            + '<details><summary>Parameters used (SI)</summary>' + table(['parameter', 'value'], rows) + '</details>')


def poles(d: dict) -> str:
    seed = d['poles'] and d['poles'][0]['seed_pole'] is not None
    rows = []
    for r in d['poles']:
        rigid = r['role'] == 'rigid-body'
        row = [fmt(r['pole'], 7), esc(r['role']), 'no (cancelled by s)' if rigid else 'yes',
               '&mdash;' if rigid else fmt(r['time_constant'], 4), fmt(r['natural_frequency'], 5),
               '&mdash;' if rigid else fmt(r['damping_ratio'], 3)]
        if seed:
            row.append(fmt(r['seed_pole'], 7))
        rows.append(row)
    header = ['pole (1/s)', 'kind', 'pole of G2?', '1/|Re| (s)', '|p| (rad/s)', 'damping ratio']
    if seed:
        header.append('same pole of the seed&rsquo;s printed G1')
    zeros = ', '.join(fmt(z, 7) for z in d['zeros']) or 'none'
    return (table(header, rows, 'num')
            + f'<p>Zeros (G1 and G2 share the numerator): <b>{zeros}</b> (= &minus;Kf/Bf: the spring-damper '
              'path from the active to the passive cart). G2 = s&middot;G1 has the poles of G1 except the one '
              'at s = 0, which the s cancels.</p>' + figures(d))


def shape(d: dict) -> str:
    fast = d['fast']
    parts = [f'<p>The velocity step response of G2 is a sum of one exponential mode per pole plus the final value '
             f'G2(0) = {fmt(d["dc_gain"])} m/s per volt. The poles set the shape of each mode:</p><ul>',
             f'<li><b>{fmt(fast["pole"])}</b>: the electrical (armature L/R) pole, time constant '
             f'{fmt(fast["time_constant"], 3)} s; it is over within a millisecond and only rounds the very start '
             '(the current builds up almost instantly).</li>']
    for p in d['real_slow']:
        parts.append(f'<li><b>{fmt(p["pole"])}</b>: a real, non-oscillating mode, time constant '
                     f'{fmt(p["time_constant"], 3)} s (the motor&rsquo;s back-EMF and viscous damping bringing the '
                     'whole chain to its terminal speed).</li>')
    for p in d['oscillatory']:
        which = 'the spring mode' if len(d['oscillatory']) == 1 else 'a spring mode'
        parts.append(f'<li><b>{fmt(p["pole"])}</b> and its conjugate: {which}, the carts oscillating against each '
                     f'other at {fmt(p["frequency"], 4)} rad/s ({fmt(p["hz"], 3)} Hz) with damping ratio '
                     f'{fmt(p["damping_ratio"], 3)}; its envelope decays as exp({fmt(p["pole"].real, 4)} t), time '
                     f'constant {fmt(p["time_constant"], 3)} s. This mode gives the overshoot and ripple.</li>')
    parts.append('</ul><p>All poles are in the open left half plane, so the velocity settles to a constant: the '
                 'position (G1 = G2/s) then ramps, which is the free integrator of G1.</p>')
    return ''.join(parts)


STEPINFO_UNITS = {'RiseTime': 's', 'SettlingTime': 's', 'SettlingMin': 'm/s', 'SettlingMax': 'm/s', 'Overshoot': '%',
                  'Undershoot': '%', 'Peak': 'm/s', 'PeakTime': 's'}


def stepinfo(d: dict) -> str:
    si, setter = d['stepinfo'], d['setter']
    rows = [[k, fmt(si[k]), u] for k, u in STEPINFO_UNITS.items()]
    mrows = [[fmt(x['pole'], 6) + (' (&plusmn;j pair)' if x['pole'].imag else ''), fmt(x['amplitude'], 4),
              fmt(x['time_constant'], 4), fmt(x['time_below_2pct'], 4)] for x in d['modes']]
    return ('<p>Unit step of Va (1 V), output the passive-cart velocity (G2), MATLAB stepinfo conventions '
            '(2 % band, 10&ndash;90 % rise).</p>' + table(['metric', 'value', 'unit'], rows, 'num') +
            f'<p><b>Dominant pole: {fmt(d["dominant_pole"])}</b> (and its conjugate) &mdash; of the poles of G2 it '
            'has the smallest |Re|, so its envelope exp(Re&middot;t) is the last to decay: time constant 1/|Re| = '
            f'{fmt(d["dominant_time_constant"], 4)} s; 4/|Re| = {fmt(d["dominant_4_over_re"], 4)} s is when an '
            'envelope of full amplitude would fall below 2 %. Each mode&rsquo;s actual amplitude (its residue in '
            'the step response, relative to the final value) refines this:</p>'
            + table(['pole (1/s)', 'amplitude / final value', '1/|Re| (s)', 'below 2 % after (s)'], mrows, 'num') +
            f'<p>The mode of <b>{fmt(setter["pole"])}</b> is the last to fall inside the 2 % band '
            f'(its envelope after {fmt(setter["time_below_2pct"], 4)} s): it sets the settling time. The measured '
            f'settling time, {fmt(si["SettlingTime"], 4)} s, is the last time a crest of that oscillation leaves the '
            'band, a little before its envelope does. The other modes are inside the band earlier.</p>')


def simulation(d: dict) -> str:
    return ('<p>A 1 V step of Va on the physical model of the parameters. Largest difference between the '
            f'numerical simulation and the analytic solution: <b>{fmt(d["max_difference"], 3)} m/s</b> (final value '
            f'{fmt(d["final_value"])} m/s). The discrete rig (flexcart_core.rig: exact ZOH at 1 kHz, 12-bit D/A, '
            'scaled by the voltage the D/A applied) differs from the analytic curve by at most '
            f'{fmt(d["rig_max_difference"], 3)} m/s over {fmt(d["rig_duration"], 3)} s. The left panels show the '
            f'first {fmt(d["window"], 3)} s, where the response moves; the right ones the whole '
            f'{fmt(d["duration"], 3)} s.</p>' + figures(d))


def energy(d: dict) -> str:
    rows = [[fmt(r['pole'], 6), esc(r['role']), '&mdash;' if r['decay_rate'] is None else fmt(r['decay_rate'], 5)]
            for r in d['rows']]
    verdict = ('Yes: every pole except the one at s = 0 has a negative real part' if d['dissipative_except_rigid_body']
               else f'No: {d["unstable_poles"]} pole(s) have Re &ge; 0')
    return (f'<p><b>{verdict}.</b> A mode exp(p t) carries energy proportional to |exp(p t)|&sup2; = exp(2 Re(p) t): '
            'with Re(p) &lt; 0 the friction (B1, B2, Bf, Bm) and the armature resistance take energy out of it. '
            'The pole at 0 of G1 is the rigid-body translation of the whole chain (the integrator from velocity to '
            'position): no spring ties the carts to the ground, so a displaced chain stores no energy; that mode '
            'is marginal &mdash; neither stores nor dissipates. It is cancelled in G2.</p>'
            + table(['pole of G1 (1/s)', 'kind', 'energy decay rate 2&middot;Re(p) (1/s)'], rows, 'num'))


def bonus(d: dict) -> str:
    parts = []
    sym = d['symbolic']
    if sym is not None:
        rows = [[m.inline(m.symbol(name)), m.inline(expr), fmt(value, 9)] for name, expr, value in sym['coefficients']]
        parts.append('<p>sympy solves the Laplace-domain equations (unknowns Ia, &Theta;g, Fc, X1..Xn) by Cramer&rsquo;s '
                     'rule:</p><div class="wide">' + m.block(m.lhs('G', '1'), sym['g1_mathml']) + '</div>'
                     + '<p>and G2(s) = s&middot;G1(s): the same numerator over the denominator divided by s.</p>'
                     + '<p>Normalized (leading denominator coefficient 1), each coefficient as a formula and, beside '
                       'it, its value for these parameters; substituting the parameters reproduces the numerical G1 '
                       f'to a relative {fmt(sym["agreement"], 2)}:</p>'
                     + '<div class="wide">' + table(['coefficient', 'formula', 'value'], rows, 'num formula') + '</div>')
    seed = d['seed']
    if seed is not None:
        rows = [[k, fmt(c['derived'], 10), fmt(c['seed'], 10), f'{c["rel_error"]:+.2e}', f'{c["print_resolution"]:.1e}']
                for k, c in seed['coefficients'].items()]
        parts.append('<h3>Against the seed&rsquo;s printed G1</h3>'
                     '<p>Physical derivation (every term kept): max relative coefficient error '
                     f'<b>{seed["max_rel_error"]:.3e}</b>. The numerator matches to print precision; the denominator '
                     'does not.</p>' + table(['coefficient', 'derived', 'seed', 'relative error',
                                             'print resolution (0.005/|seed|)'], rows, 'num'))
        trows = []
        for r in seed['interpretations']:
            errs = ' '.join(f'{k} {c["rel_error"]:+.1e}' for k, c in r['coefficients'].items())
            trows.append([esc(r['interpretation']), esc(r['description']), f'{r["max_rel_error"]:.2e}',
                          'yes' if r['within_print_precision'] else 'no', esc(errs)])
        best = seed['best']
        parts.append('<p>Readings of the parameters tried (each a change of the parameters in the same derivation), '
                     f'best first. <b>{esc(best["interpretation"])}</b>: {esc(best["description"])} &mdash; every '
                     'coefficient within half a unit of the seed&rsquo;s last printed digit '
                     f'(max {best["max_rel_error"]:.1e}). The seed&rsquo;s G1 therefore omits the passive '
                     'cart&rsquo;s viscous friction; this report keeps it.</p>'
                     + table(['reading', 'what it changes', 'max rel. error', 'within print precision',
                              'per-coefficient errors'], trows, 'num'))
    return ''.join(parts)
