"""HTML of the Q5 (longer chains) and ladder sections, from their data dicts (chains.py)."""
from __future__ import annotations

from .html import esc, figures, fmt, grid_text, range_text, table


def _trend(values, down: str, up: str) -> str:
    """`down` if values strictly decrease, `up` if they strictly increase, else 'changes'."""
    pairs = list(zip(values, values[1:]))
    if pairs and all(b < a for a, b in pairs):
        return down
    if pairs and all(b > a for a, b in pairs):
        return up
    return 'changes'


def _approach(a) -> str:
    if a is None:
        return 'none'
    return (f'{fmt(a["value"], 4)} (Kp = {fmt(a["kp"], 4)}, Kd = {fmt(a["kd"], 3)}; Ts {fmt(a["settling_time"], 4)} s, '
            f'OS {fmt(a["overshoot"], 3)} %)')


def _open_rows(cases) -> list:
    def row(label, fn):
        return [label] + [fn(c) for c in cases]

    def springs(c):
        return '<br>'.join(f'{fmt(x["frequency"], 4)} rad/s, &zeta; = {fmt(x["damping_ratio"], 3)}'
                           for x in c['spring_modes']) or 'none'

    def zeros(c):
        return ', '.join(f'{fmt(v, 7)} (&times;{k})' for v, k in c['zeros']) or 'none'
    return [
        row('G1 order (denominator degree)', lambda c: str(c['order'])),
        row('numerator degree', lambda c: str(c['numerator_degree'])),
        row('relative degree; high-frequency phase', lambda c: f'{c["relative_degree"]}; {-90 * c["relative_degree"]}&deg;'),
        row('poles at s = 0 (system type)', lambda c: str(c['integrators'])),
        row('armature pole (1/s)', lambda c: fmt(c['armature_pole'], 8)),
        row('real mechanical pole (1/s)', lambda c: fmt(c['back_emf_pole'], 5) if c['back_emf_pole'] is not None else 'none'),
        row('spring modes |p|, damping ratio', springs),
        row('dominant pole (1/s); 4/|Re| (s)', lambda c: f'{fmt(c["dominant_pole"], 4)}; {fmt(c["dominant_4_over_re"], 3)}'),
        row('zeros (1/s)', zeros),
        row('constant coefficients of G1 (monic Gd): Gd(0); Gn(0)', lambda c: f'{fmt(c["gd0"])}; {fmt(c["gn0"], 6)}'),
        row('G2(0), terminal speed per volt ((m/s)/V)', lambda c: fmt(c['g2_dc_gain'], 6)),
        row('phase crossover &omega;<sub>180</sub> (rad/s)', lambda c: fmt(c['w180'], 4)),
        row('P-only gain limit 1/|G1(j&omega;<sub>180</sub>)| (V/m)', lambda c: fmt(c['p_gain_limit'], 4)),
    ]


def _closed_rows(d) -> list:
    cases = d['cases']

    def row(label, fn):
        return [label] + [fn(c) for c in cases]

    def best(c):
        b = c['best']
        return 'none' if b is None else f'Kp = {fmt(b[0], 4)}, Kd = {fmt(b[1], 3)}: Ts {fmt(b[2], 4)} s, OS {fmt(b[3], 3)} %'
    ref = {x['n_carts']: x for x in d['reference_results']}

    def reference(c):
        x = ref.get(c['n_carts'])
        if x is None:
            return '&mdash;'
        if not x['stable']:
            return 'unstable'
        return f'Ts {fmt(x["settling_time"], 4)} s, OS {fmt(x["overshoot"], 4)} % ({"meets" if x["feasible"] else "fails"})'
    rows = [
        row('stable points', lambda c: f'{c["stable_count"]} ({fmt(100 * c["stable_count"] / c["points"], 3)} %)'),
        row('stable Kp range', lambda c: range_text(c['stable_kp_range'], 'V/m', 4)),
        row('stable Kd range', lambda c: range_text(c['stable_kd_range'], 'V&middot;s/m', 4)),
        row('max |e<sub>ss</sub>| over the stable points (final value theorem)', lambda c: fmt(c['sse_max_abs'])),
        row('feasible points', lambda c: f'{c["feasible_count"]} ({fmt(100 * c["feasible_count"] / c["points"], 3)} %)'),
        row('feasible Kp range', lambda c: range_text(c['feasible_kp_range'], 'V/m', 4)),
        row('feasible Kd range', lambda c: range_text(c['feasible_kd_range'], 'V&middot;s/m', 4)),
        row('best feasible pair (shortest settling time)', best),
        row('min Ts (s) among stable points with OS &lt; 10 %', lambda c: _approach(c['approach']['min_settling_time'])),
        row('min OS (%) among stable points with Ts &lt; 5 s', lambda c: _approach(c['approach']['min_overshoot'])),
        row('min of max(Ts/5 s, OS/10 %) (&lt; 1: meets)', lambda c: _approach(c['approach']['min_spec_ratio'])),
    ]
    if d['reference_gains'] is not None:
        kp0, kd0 = d['reference_gains']
        rows.append(row(f'N = {cases[0]["n_carts"]} best pair (Kp = {fmt(kp0, 4)}, Kd = {fmt(kd0, 3)}) on this chain',
                        reference))
    return rows


def _stays(d) -> list:
    cases = d['cases']
    stays = []
    if all(c['integrators'] == 1 for c in cases):
        sse_zero = all(c['sse_max_abs'] == 0.0 for c in cases if c['stable_count'])
        stays.append('<li><b>Type 1, zero steady-state error.</b> Every G1 has exactly one pole at s = 0 '
                     '(Gd(0) = 0: no spring ties the chain to the ground) and Gn(0) &ne; 0, so by the final value '
                     'theorem e<sub>ss</sub> = Cd(0)Gd(0)/(Cd(0)Gd(0) + Cn(0)Gn(0)) = 0 wherever the loop is stable'
                     + (' (max |e<sub>ss</sub>| over the stable points: 0 for every N)' if sse_zero else '')
                     + '. The 5 % requirement never binds; settling time and overshoot decide.</li>')
    stays.append(f'<li><b>The armature pole</b> stays at {fmt(d["armature_mean"], 7)} 1/s (&asymp; &minus;Ra/La = '
                 f'{fmt(d["ra_over_la"], 6)}; spread over N: {d["armature_spread"]:.1e} relative): the electrical '
                 'time constant does not see the chain.</li>')
    dc = [c['g2_dc_gain'] for c in cases]
    stays.append(f'<li><b>The terminal speed per volt</b> G2(0) = {fmt(min(dc), 5)} &hellip; {fmt(max(dc), 5)} (m/s)/V. '
                 'In steady motion the springs carry no load: G2(0) = F/(Ra&Sigma;B + Ke F) with F = N Kt/rg, '
                 'Ke = N Kb/rg and &Sigma;B all viscous friction on the chain. The motor sets it: back-EMF '
                 f'Ke F = {fmt(d["back_emf"], 4)} N&middot;s/m and reflected shaft friction Ra Bm N&sup2;/rg&sup2; = '
                 f'{fmt(d["ra_bm"], 4)} N&middot;s/m, against Ra B = {fmt(d["ra_b"], 3)} N&middot;s/m added by each '
                 'extra cart.</li>')
    if d['zeros_repeat_coupling']:
        stays.append(f'<li><b>The zeros</b> stay at &minus;Kf/Bf = {fmt(cases[0]["zeros"][0][0], 6)} 1/s (the last '
                     'coupling repeated): the force reaches the last cart through N &minus; 1 spring-damper '
                     'couplings, Gn = F &prod;(Bf s + Kf), so there are N &minus; 1 of them, all minimum phase.</li>')
    kp_min = [c['stable_kp_range']['min'] for c in cases if c['stable_kp_range'] is not None]
    if kp_min and min(kp_min) > 0:
        stays.append('<li><b>Kp &gt; 0 is needed</b> for every N: the constant term of the characteristic '
                     'polynomial is Kp&middot;Gn(0).</li>')
    return stays


def _verdict(d) -> str:
    cases, ns = d['cases'], [c['n_carts'] for c in d['cases']]
    failing = [c for c in cases if c['feasible_count'] == 0]
    if not failing:
        verdict = ('<b>A PD on the last cart still meets the spec for every N here</b>: best settling times '
                   f'{", ".join(fmt(c["best"][2], 3) for c in cases)} s with overshoot '
                   f'{", ".join(fmt(c["best"][3], 3) for c in cases)} %.'
                   + (f' {d["common_feasible_count"]} grid pairs meet it for all of N = {", ".join(map(str, ns))} '
                      'at once.' if len(cases) > 1 else ''))
    else:
        parts = []
        for c in failing:
            a = c['approach']
            ts, os_, ratio = a['min_settling_time'], a['min_overshoot'], a['min_spec_ratio']
            parts.append(f'N = {c["n_carts"]}: no grid pair meets the spec; with OS &lt; 10 % the shortest settling '
                         f'time is {fmt(ts["value"], 4) + " s, " + fmt(a["settling_time_miss"], 3) + " s too long" if ts else "never reached"}'
                         '; with Ts &lt; 5 s the smallest overshoot is '
                         f'{fmt(os_["value"], 4) + " %, " + fmt(a["overshoot_miss"], 3) + " points too high" if os_ else "never reached"}'
                         f'; the best pair misses its worst requirement by a factor {fmt(ratio["value"], 3) if ratio else "&infin;"}')
        verdict = '<b>A PD on the last cart cannot meet the spec for every N</b>: ' + '; '.join(parts) + '.'
    transfer = ''
    if d['reference_gains'] is not None and len(cases) > 1:
        later = d['reference_results'][1:]
        if any(not x['feasible'] for x in later):
            transfer = (f' The gains that are best for N = {ns[0]} do not carry over: on the longer chains they give '
                        + ', '.join(f'N = {x["n_carts"]}: ' + ('unstable' if not x['stable'] else
                                    f'Ts {fmt(x["settling_time"], 3)} s, OS {fmt(x["overshoot"], 3)} %') for x in later)
                        + '; each chain length needs its own tuning.')
        else:
            transfer = f' The gains that are best for N = {ns[0]} also meet the spec on the longer chains.'
    return f'<li><b>Can a PD on the last cart meet the spec?</b> {verdict}{transfer}</li>'


def _changes(d) -> list:
    cases = d['cases']
    if len(cases) < 2:
        return [f'<li>Only one chain length (N = {cases[0]["n_carts"]}) was asked for: nothing to compare.</li>',
                _verdict(d)]
    changes = [
        f'<li><b>Order and relative degree.</b> G1 has order 2N + 1 ({", ".join(str(c["order"]) for c in cases)}) '
        f'and relative degree N + 2 ({", ".join(str(c["relative_degree"]) for c in cases)}): the high-frequency '
        'phase lag grows by 90&deg; per cart.</li>',
        f'<li><b>Phase lag at low frequency.</b> The phase reaches &minus;180&deg; at '
        f'{", ".join(fmt(c["w180"], 3) for c in cases)} rad/s, so the proportional gain the loop tolerates '
        f'{_trend([c["p_gain_limit"] for c in cases], "falls", "grows")}: '
        f'P-only limit {", ".join(fmt(c["p_gain_limit"], 3) for c in cases)} V/m.</li>']
    modes = [x for c in cases for x in c['spring_modes']]
    if modes:
        changes.insert(1, '<li><b>Extra lightly damped modes.</b> N &minus; 1 spring modes '
                       f'({", ".join(str(len(c["spring_modes"])) for c in cases)}), damping ratios '
                       f'{fmt(min(x["damping_ratio"] for x in modes), 2)} &hellip; '
                       f'{fmt(max(x["damping_ratio"] for x in modes), 2)}; the lowest one has '
                       f'{", ".join(fmt(c["spring_modes"][0]["frequency"], 3) for c in cases if c["spring_modes"])} '
                       'rad/s. The dominant pole (the slowest envelope) has real part '
                       f'{", ".join(fmt(c["dominant_pole"].real, 3) for c in cases)} 1/s.</li>')

    def kp_max(key):
        return ', '.join(fmt(c[key]['max'], 4) if c[key] else 'none' for c in cases)
    changes.append(f'<li><b>The stable region {_trend([c["stable_count"] for c in cases], "shrinks", "grows")}</b>: '
                   f'{", ".join(str(c["stable_count"]) for c in cases)} stable points, Kp up to '
                   f'{kp_max("stable_kp_range")} V/m'
                   + ('; on this grid each region lies inside the previous one' if d['nested_stable'] else '')
                   + f'. The feasible region {_trend([c["feasible_count"] for c in cases], "shrinks", "grows")}: '
                   f'{", ".join(str(c["feasible_count"]) for c in cases)} points, Kp up to '
                   f'{kp_max("feasible_kp_range")} V/m.</li>')
    changes.append(_verdict(d))
    return changes


def chains(d: dict) -> str:
    cases = d['cases']
    head = ['quantity'] + [f'N = {c["n_carts"]}' for c in cases]
    lc = d['last_cart']
    return (f'<p>Chains of N carts: cart 0 on the motor, the PD on the position of the last cart; the extra carts '
            f'repeat the last cart and coupling of the parameters (M = {fmt(lc["mass"])} kg, Kf = '
            f'{fmt(lc["stiffness"])} N/m, Bf = {fmt(lc["damping"])} N&middot;s/m). Gain plane: '
            f'{grid_text(d["grid"])}, {esc(d["form"])} PD, &tau; = {fmt(d["tau"])} s; same requirements as Part 2.</p>'
            '<h3>The open loop</h3>' + table(head, _open_rows(cases), 'num')
            + '<h3>The PD loop on the gain plane</h3>' + table(head, _closed_rows(d), 'num')
            + figures(d)
            + '<h3>The answer</h3><p><b>What stays the same</b></p><ul>' + ''.join(_stays(d)) + '</ul>'
            + '<p><b>What changes</b></p><ul>' + ''.join(_changes(d)) + '</ul>')


GRAPH_TEXT = {'none': 'the ROS graph rungs (5, 6) are not run for this page: <code>flexcart ladder</code> runs them',
              'lockstep': 'rung 6 (the ROS graph in realtime) is not run for this page: <code>flexcart ladder</code> '
                          'runs it',
              'all': ''}


def ladder(d: dict) -> str:
    head = ['variant', 'step (m)', 'rung', 'RiseTime (s)', 'SettlingTime (s)', 'Overshoot (%)', 'SSE (%)',
            'peak command (V)', 'peak current (A)', 'status']
    rows = []
    for r in d['rows']:
        info = r['stepinfo']
        rows.append([esc(r['variant']), fmt(r['step']), f'{r["rung"]}. {esc(r["name"])}', fmt(info.get('RiseTime'), 4),
                     fmt(info.get('SettlingTime'), 4), fmt(info.get('Overshoot'), 4),
                     fmt(100 * r['sse'], 3) if r['sse'] is not None else 'NaN', fmt(r['peak_command'], 4),
                     fmt(r['peak_current'], 4), esc(r['status'] + (f': {r["note"]}' if r['note'] else ''))])
    not_run = ''
    if d['not_run'] and GRAPH_TEXT[d['graph']]:
        not_run = f' The table shows the rungs that ran; {GRAPH_TEXT[d["graph"]]}.'
    rm = d['remedy']
    return (f'<p>Gains Kp = {fmt(d["kp"])} V/m, Kd = {fmt(d["kd"])} V&middot;s/m ({esc(d["how"])}). Rungs: (1) the '
            'continuous linear loop, (2) the sampled PD with ZOH, (3) + D/A and encoder quantization and the &plusmn;5 V '
            'supply, (4) + end stops and the motor current check, (5) the ROS graph in lockstep, (6) in realtime.'
            f'{not_run} With the PD on the error a step of r metres asks for about '
            f'{"Kd/&tau;" if d.get("form") == "filtered-pd" else "(Kp + Kd/&tau;)"} r = '
            f'{fmt(d["kick"])} r volts at once, so the supply reshapes every large step; the remedy '
            f'(derivative on the {esc(rm["derivative_on"])} + a {fmt(rm["rate_limit"])} m/s reference rate limit) '
            'removes the kick. The colours are those of the models elsewhere in the page (the linear loop black, '
            'the rig orange).</p>' + table(head, rows, 'num') + figures(d))
