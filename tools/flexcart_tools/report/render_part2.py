"""HTML of the Part 2 sections, from their data dicts (part2.py)."""
from __future__ import annotations

from . import mathml as m
from .html import controller_text, count, esc, figures, fmt, grid_text, region_text, table
from .render_part1 import coefficient_table

CLOSED_LOOP = ('<msub><mi>C</mi><mi>n</mi></msub><mo>&InvisibleTimes;</mo><msub><mi>G</mi><mi>n</mi></msub>',
               '<msub><mi>C</mi><mi>d</mi></msub><mo>&InvisibleTimes;</mo><msub><mi>G</mi><mi>d</mi></msub><mo>+</mo>'
               '<msub><mi>C</mi><mi>n</mi></msub><mo>&InvisibleTimes;</mo><msub><mi>G</mi><mi>n</mi></msub>')


def _controller_ml(form: str) -> str:
    import sympy as sp
    kp, kd, tau, s = sp.symbols('K_p K_d tau s')
    den = m.terms([(tau, 1), (sp.Integer(1), 0)])
    if form == 'filtered-derivative':
        return m.block(m.lhs('C', ''), m.ml(kp), '<mo>+</mo>', m.fraction(m.ml(kd * s), den))
    return m.block(m.lhs('C', ''), m.fraction(m.terms([(kd, 1), (kp, 0)]), den))


def closed_loop(d: dict) -> str:
    rows = [[fmt(p['pole'], 7), fmt(p['time_constant'], 4), fmt(p['magnitude'], 5),
             '&mdash;' if p['damping_ratio'] is None else fmt(p['damping_ratio'], 3)] for p in d['poles']]
    verdict = 'all in the left half plane: stable' if d['stable'] else 'NOT all in the left half plane: unstable'
    return (f'<p>Unity feedback on the passive-cart position (H = 1), {controller_text(d["form"], d["tau"])}:</p>'
            + _controller_ml(d['form'])
            + '<p>With C = Cn/Cd and G1 = Gn/Gd the closed loop is</p>'
            + m.block('<mi>T</mi><mo>(</mo><mi>s</mi><mo>)</mo><mo>=</mo>',
                      m.fraction('<mi>Y</mi><mo>(</mo><mi>s</mi><mo>)</mo>', '<mi>R</mi><mo>(</mo><mi>s</mi><mo>)</mo>'),
                      '<mo>=</mo>', m.fraction(*CLOSED_LOOP))
            + f'<p>Gains ({esc(d["how"])}): <b>Kp = {fmt(d["kp"])} V/m, Kd = {fmt(d["kd"])} V&middot;s/m</b>:</p>'
            + m.block(m.lhs('C', ''), m.tf(d['cn'], d['cd']))
            + '<div class="tf"><div>' + m.block('<mi>T</mi><mo>(</mo><mi>s</mi><mo>)</mo><mo>=</mo>',
                                                m.general_tf(d['num'], d['den'], 'c', 'd'))
            + m.block('<mi>T</mi><mo>(</mo><mi>s</mi><mo>)</mo><mo>=</mo>', m.tf(d['num'], d['den']))
            + '</div>' + coefficient_table(d['num'], d['den'], 'c', 'd') + '</div>'
            + f'<p>Closed-loop poles ({verdict}):</p>'
            + table(['pole (1/s)', '1/|Re| (s)', '|p| (rad/s)', 'damping ratio'], rows, 'num'))


def _plant_note(plant: str) -> str:
    return '' if plant == 'derived' else ' Plant: the seed&rsquo;s printed G1 (--plant seed).'


def stability(d: dict) -> str:
    kp = d['stable_kp_range']
    note = ''
    if kp is not None and kp['min'] > 0:
        note = (f' Every stable point has Kp &gt; 0 (smallest stable Kp on the grid: {fmt(kp["min"])} V/m): '
                'the constant term of the characteristic polynomial is Kp&middot;b0, and a Hurwitz polynomial '
                'needs every coefficient positive; with Kp = 0 the free integrator of G1 stays a closed-loop '
                'pole at 0.')
    share = 100 * d['stable_count'] / d['points']
    g = d['grid']
    command = ('the grid of <code>flexcart scan</code>' if (g['kp']['n'], g['kd']['n']) == (401, 201) else
               f'<code>flexcart scan --kp {fmt(g["kp"]["min"])} {fmt(g["kp"]["max"])} {g["kp"]["n"]} '
               f'--kd {fmt(g["kd"]["min"])} {fmt(g["kd"]["max"])} {g["kd"]["n"]}</code>')
    return (f'<p>Scan of {grid_text(g)} ({command}), {esc(d["form"])} PD, '
            f'&tau; = {fmt(d["tau"])} s.{_plant_note(d["plant"])} A point is stable when every closed-loop pole has '
            f'Re &lt; 0. <b>{count("stable_count", d["stable_count"])} of {d["points"]} points are stable</b> '
            f'({fmt(share, 3)} %), spanning {region_text(d["stable_kp_range"], d["stable_kd_range"])}.{note}</p>'
            + figures(d))


def surfaces(d: dict) -> str:
    out = ''
    if d['settling'] is not None:
        ts, os_ = d['settling'], d['overshoot']
        out = (f'<p>Over the stable points of the {d["grid"]["kp"]["n"]} &times; {d["grid"]["kd"]["n"]} grid: '
               f'settling time from {fmt(ts["min"], 4)} s (at Kp = {fmt(ts["argmin"][0])}, Kd = '
               f'{fmt(ts["argmin"][1])}) to {fmt(ts["max"], 4)} s; overshoot from {fmt(os_["min"], 4)} % to '
               f'{fmt(os_["max"], 4)} %. Near the stability boundary a closed-loop pole approaches the imaginary '
               f'axis, so both grow without bound there; the surfaces draw values above {fmt(d["settling_clip"])} s '
               f'and {fmt(d["overshoot_clip"])} % at that level (a flat top) to keep the useful region readable; the '
               'settling time on a logarithmic axis, the overshoot turned to show its low floor. '
               f'Exact metrics (MATLAB stepinfo definitions) at every point; {d["fallback_points"]} point(s) needed '
               'the per-point exact stepinfo instead of the batched evaluation.</p>')
    return out + figures(d)


def sse(d: dict) -> str:
    tail = (f'gives e<sub>ss</sub> = 1 &minus; T(0) = <b>{fmt(d["sse"])}</b>, inside the 5 % requirement.</p>'
            if d['stable'] else 'is <b>unstable</b>: the final value theorem does not apply and there is no '
                                'steady state.</p>')
    return ('<p>For a unit step R(s) = 1/s the error is E(s) = R(s)/(1 + C(s) G1(s)), so by the final value theorem '
            '(valid because the closed loop is stable)</p>'
            + m.block('<msub><mi>e</mi><mi>ss</mi></msub><mo>=</mo><munder><mo>lim</mo><mrow><mi>s</mi><mo>&rarr;</mo>'
                      '<mn>0</mn></mrow></munder><mi>s</mi><mo>&InvisibleTimes;</mo><mi>E</mi><mo>(</mo><mi>s</mi>'
                      '<mo>)</mo><mo>=</mo>',
                      m.fraction('<msub><mi>C</mi><mi>d</mi></msub><mo>(</mo><mn>0</mn><mo>)</mo>'
                                 '<msub><mi>G</mi><mi>d</mi></msub><mo>(</mo><mn>0</mn><mo>)</mo>',
                                 '<msub><mi>C</mi><mi>d</mi></msub><mo>(</mo><mn>0</mn><mo>)</mo>'
                                 '<msub><mi>G</mi><mi>d</mi></msub><mo>(</mo><mn>0</mn><mo>)</mo><mo>+</mo>'
                                 '<msub><mi>C</mi><mi>n</mi></msub><mo>(</mo><mn>0</mn><mo>)</mo>'
                                 '<msub><mi>G</mi><mi>n</mi></msub><mo>(</mo><mn>0</mn><mo>)</mo>'))
            + f'<p>G1 has the free integrator of the rigid-body mode: Gd(0) = {fmt(d["gd0"])} exactly, while '
              f'Cn(0) Gn(0) = Kp &middot; b0 = {fmt(d["kp"])} &times; {fmt(d["gn0"])} &ne; 0. Hence '
              '<b>e<sub>ss</sub> = 0</b> for every stabilizing gain pair with Kp &ne; 0 (the plant is type 1; the PD '
              'adds no pole at 0 and needs none). For the chosen gains the closed loop ' + tail)


def feasible(d: dict) -> str:
    text = (f'<p>Feasible = stable, settling time &lt; 5 s, overshoot &lt; 10 % and |e<sub>ss</sub>| &lt; 5 %.'
            f'{_plant_note(d["plant"])} The steady-state error is 0 at every stable point (final value theorem, '
            'above), so the feasible region is the stable region minus the points that settle too slowly '
            f'({d["slow_count"]}) or overshoot too much ({d["overshoot_count"]} more). '
            f'<b>{count("feasible_count", d["feasible_count"])} of {d["points"]} points are feasible</b>: '
            f'{region_text(d["feasible_kp_range"], d["feasible_kd_range"])}.')
    best = d['best_feasible']
    if best is not None:
        text += (f' Shortest settling time among them: Kp = {count("best_kp", fmt(best["kp"]))} V/m, '
                 f'Kd = {count("best_kd", fmt(best["kd"]))} V&middot;s/m (settling {fmt(best["settling_time"], 4)} s, '
                 f'overshoot {fmt(best["overshoot"], 4)} %).')
    return text + '</p>' + figures(d)


def _mark(good: bool) -> str:
    return '<b class="ok">meets</b>' if good else '<b class="fail">fails</b>'


def simulation(d: dict) -> str:
    rows = []
    for name, r in d['rows']:
        ok = r['meets']
        rows.append([esc(name), f'{fmt(r["settling_time"], 4)} s ({_mark(ok["settling_time"])})',
                     f'{fmt(r["overshoot"], 4)} % ({_mark(ok["overshoot"])})',
                     f'{fmt(100 * r["sse"], 3)} % ({_mark(ok["sse"])})', 'yes' if r['all'] else 'no'])
    rig, notes = d['rig'], []
    if rig['saturated']:
        notes.append(f'the PD asks for up to {fmt(rig["peak_command"], 4)} V, more than the &plusmn;'
                     f'{fmt(rig["voltage_limit"])} V the amplifier delivers, so the rig run saturates')
    if rig['over_current']:
        notes.append(f'the motor current peaks at {fmt(rig["peak_current"], 3)} A, above the recommended '
                     f'{fmt(rig["max_current"])} A')
    if rig['reached_end_stop']:
        notes.append('a cart reached an end stop')
    text = ('<p>On the rig: ' + '; '.join(notes) + '.</p>') if notes else \
        '<p>On the rig the voltage stays within its limit and the current within its recommended maximum.</p>'
    return (f'<p>Kp = {fmt(d["kp"])} V/m, Kd = {fmt(d["kd"])} V&middot;s/m ({esc(d["how"])}), '
            f'{controller_text(d["form"], d["tau"])}; step of {fmt(d["step"])} m on the passive cart from rest at '
            f'the centre, {fmt(d["duration"])} s. Requirements: settling time &lt; 5 s, overshoot &lt; 10 %, '
            'steady-state error &lt; 5 %.</p>'
            + table(['model', 'settling time', 'overshoot', 'steady-state error', 'all met'], rows) + text)


def signals(d: dict) -> str:
    rows = [[r['model'], fmt(r['peak_voltage'], 4), fmt(r['peak_current'], 4), fmt(r['peak_power'], 4),
             fmt(r['energy'], 4)] for r in d['rows']]
    return ('<p>Motor power = voltage &times; current (W) at the motor terminals. The linear loop has no voltage '
            f'limit (it shows what the PD asks for); the rig clamps at &plusmn;{fmt(d["voltage_limit"])} V. Each '
            'figure shows the transient on the left and the whole run on the right; the rig is drawn in orange and '
            'the linear loop in black throughout the page.</p>'
            + table(['model', 'peak |voltage| (V)', 'peak |current| (A)', 'peak |power| (W)',
                     'electrical energy delivered (J)'], rows, 'num') + figures(d))

