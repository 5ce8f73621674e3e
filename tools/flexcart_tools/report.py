"""The design report: one self-contained HTML page answering Part 1, Part 2 and the reflection Q5
(longer chains) of the assignment from the current parameters (figures embedded as base64 PNG, no
external files or URLs).

The page is a list of sections (`SECTIONS`), each a function `ReportContext -> html fragment`.
Later work (e.g. the ladder) appends its own with `add_section`. A section
whose module is not available says so in the page (`SectionUnavailable`); it never shows
placeholder numbers.
"""
from __future__ import annotations

import base64
import html
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np


class SectionUnavailable(Exception):
    """A section cannot be produced in this build (a module it needs is missing)."""


@dataclass
class ReportContext:
    """What every section works from. Units: SI; gains Kp (V/m), Kd (V*s/m), tau (s)."""
    params: object                      # RigParams
    kp: float | None = None             # chosen PD gains (None: the section that needs them picks)
    kd: float | None = None
    tau: float = 0.005
    form: str = 'filtered-derivative'
    step_size: float = 0.1              # m, reference step of the closed-loop simulation
    scan_kp: tuple = (-200.0, 200.0, 81)   # (min, max, points) of the gain-plane scan, V/m
    scan_kd: tuple = (-10.0, 10.0, 81)     # (min, max, points), V*s/m
    chain_carts: tuple = (2, 3, 4)         # chain lengths compared in Q5
    chain_kp: tuple = (-200.0, 200.0, 401)  # Q5 gain plane (min, max, points), V/m
    chain_kd: tuple = (-10.0, 10.0, 201)    # V*s/m
    cache: dict = field(default_factory=dict)   # results shared between sections (scan, gains)

    @property
    def g1(self) -> tuple[np.ndarray, np.ndarray]:
        if 'g1' not in self.cache:
            from flexcart_plant import model
            self.cache['g1'] = model.g1_coefficients(self.params)
        return self.cache['g1']

    @property
    def g2(self) -> tuple[np.ndarray, np.ndarray]:
        num, den = self.g1
        return num, den[:-1]

    @property
    def facts(self) -> dict:
        if 'facts' not in self.cache:
            from .cmd_model import model_facts
            num, den = self.g1
            self.cache['facts'] = model_facts(num, den, self.params)
        return self.cache['facts']


@dataclass
class Section:
    key: str
    title: str
    render: Callable[[ReportContext], str]


SECTIONS: list[Section] = []


def add_section(key: str, title: str, render: Callable[[ReportContext], str], after: str | None = None) -> None:
    """Register a section; `after` = key of the section it follows (default: at the end)."""
    section = Section(key, title, render)
    if any(s.key == key for s in SECTIONS):
        SECTIONS[:] = [section if s.key == key else s for s in SECTIONS]
        return
    if after is None:
        SECTIONS.append(section)
    else:
        index = next(i for i, s in enumerate(SECTIONS) if s.key == after)
        SECTIONS.insert(index + 1, section)


def section(key: str, title: str):
    """Decorator form of add_section."""
    def wrap(fn):
        add_section(key, title, fn)
        return fn
    return wrap


# ---------------------------------------------------------------------------------------------
# HTML helpers

def esc(text) -> str:
    return html.escape(str(text))


def fmt(value, digits: int = 5) -> str:
    if value is None:
        return 'NaN'
    if isinstance(value, (complex, np.complexfloating)):
        value = complex(value)
        if value.imag == 0:
            return fmt(value.real, digits)
        return f'{value.real:.{digits}g} {"+" if value.imag > 0 else "&minus;"} {abs(value.imag):.{digits}g}j'
    if isinstance(value, (list, tuple)) and len(value) == 2:
        return fmt(complex(value[0], value[1]), digits)
    value = float(value)
    if math.isnan(value):
        return 'NaN'
    if math.isinf(value):
        return '&infin;' if value > 0 else '&minus;&infin;'
    return f'{value:.{digits}g}'


def table(header: list[str], rows: list[list], cls: str = '') -> str:
    head = ''.join(f'<th>{h}</th>' for h in header)   # headers are literal HTML of this module
    body = ''.join('<tr>' + ''.join(f'<td>{c}</td>' for c in r) + '</tr>' for r in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def figure_html(fig, caption: str) -> str:
    """The matplotlib figure as an embedded PNG (the figure is closed)."""
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format='png', dpi=110, bbox_inches='tight')
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode('ascii')
    return (f'<figure><img alt="{esc(caption)}" src="data:image/png;base64,{data}">'
            f'<figcaption>{esc(caption)}</figcaption></figure>')


def _plt():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def poly_html(coeffs, var: str = 's') -> str:
    """A polynomial, highest power first, as HTML."""
    c = list(coeffs)
    n = len(c) - 1
    terms = []
    for i, a in enumerate(c):
        p = n - i
        if a == 0:
            continue
        power = '' if p == 0 else (var if p == 1 else f'{var}<sup>{p}</sup>')
        coeff = '' if (a == 1 and power) else fmt(a, 9)
        terms.append(f'{coeff}{" " if coeff and power else ""}{power}')
    return ' + '.join(terms).replace('+ -', '&minus; ')


# ---------------------------------------------------------------------------------------------
# Part 1: the open loop

@section('p1-model', 'Part 1 &mdash; the open-loop transfer functions G1 and G2')
def section_model(ctx: ReportContext) -> str:
    from flexcart_plant import model
    p = ctx.params
    num, den = ctx.g1
    me, be, force = model.reflected_motor(p)
    rows = [[esc(k), esc(v)] for k, v in p.as_dict().items()]
    return (
        f'<p>Derived from the equations of motion (armature KVL, back-EMF, rotor moments, both carts, '
        f'rolling contact x1 = rg&theta;g). Eliminating the rack force puts the reflected rotor inertia '
        f'Jm N&sup2;/rg&sup2; = {fmt(me)} kg and friction Bm N&sup2;/rg&sup2; = {fmt(be)} N&middot;s/m on the active '
        f'cart; the motor pushes N Kt/rg = {fmt(force)} N per ampere.</p>'
        f'<p><b>G1(s) = X{p.n_carts}(s)/Va(s)</b> (m/V) = ({poly_html(num)}) / ({poly_html(den)})</p>'
        f'<p><b>G2(s) = s G1(s)</b> ((m/s)/V) = ({poly_html(num)}) / ({poly_html(den[:-1])})</p>'
        '<details><summary>Parameters used (SI)</summary>' + table(['parameter', 'value'], rows) + '</details>')


def _pole_zero_figure(ctx: ReportContext) -> str:
    plt = _plt()
    f = ctx.facts
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, zoom in zip(axes, (False, True)):
        for key, marker, label in (('poles_G1', 'x', 'poles of G1 (G2: same, without 0)'), ('zeros_G1', 'o', 'zeros of G1 and G2')):
            pts = np.array(f[key]) if f[key] else np.zeros((0, 2))
            if zoom:
                pts = pts[np.abs(pts[:, 0]) < 200] if pts.size else pts
            ax.scatter(pts[:, 0] if pts.size else [], pts[:, 1] if pts.size else [], marker=marker, s=70,
                       facecolors='none' if marker == 'o' else None, edgecolors='C1' if marker == 'o' else None,
                       color='C0' if marker == 'x' else None, label=label)
        ax.axvline(0, color='k', lw=0.6)
        ax.axhline(0, color='k', lw=0.6)
        ax.set_xlabel('Re (1/s)')
        ax.set_ylabel('Im (rad/s)')
        ax.grid(alpha=0.3)
        ax.set_title('near the origin (|Re| < 200)' if zoom else 'all poles and zeros (symmetric log axis)')
        if not zoom:
            ax.set_xscale('symlog', linthresh=10.0)
    axes[0].legend(fontsize=8)
    return figure_html(fig, 'Pole-zero map of G1 and G2 (x: poles, o: zeros)')


@section('p1-poles', 'Q1 &mdash; poles and zeros of G1 and G2')
def section_poles(ctx: ReportContext) -> str:
    from flexcart_plant import model
    f = ctx.facts
    seed_poles = model.roots_of(model.SEED_G1_DEN) if ctx.params.n_carts == 2 else None
    rows = []
    for k, r in enumerate(f['pole_details_G1']):
        in_g2 = 'no (cancelled by s)' if r['role'] == 'rigid-body' else 'yes'
        row = [fmt(r['pole'], 7), esc(r['role']), in_g2,
               '&mdash;' if r['role'] == 'rigid-body' else fmt(r['time_constant'], 4),
               fmt(r['natural_frequency'], 5), '&mdash;' if r['role'] == 'rigid-body' else fmt(r['damping_ratio'], 3)]
        if seed_poles is not None:
            row.append(fmt(seed_poles[k], 7))
        rows.append(row)
    zeros = ', '.join(fmt(z, 7) for z in f['zeros_G1']) or 'none'
    header = ['pole', 'kind', 'pole of G2?', '1/|Re| (s)', '|p| (rad/s)', 'damping ratio']
    if seed_poles is not None:
        header.append('same pole of the seed&rsquo;s printed G1')
    return (table(header, rows, 'num')
            + f'<p>Zeros (G1 and G2 share the numerator): <b>{zeros}</b> (= &minus;Kf/Bf: the spring-damper '
              f'path from the active to the passive cart). G2 = s&middot;G1 has the poles of G1 except the one '
              f'at s = 0, which the s cancels.</p>' + _pole_zero_figure(ctx))


@section('p1-shape', 'Q1 &mdash; how the poles shape the velocity step response')
def section_shape(ctx: ReportContext) -> str:
    f = ctx.facts
    poles = [complex(*p) for p in f['poles_G2']]
    fast = min(poles, key=lambda p: p.real)
    oscillatory = [p for p in poles if p.imag > 0]
    real_slow = [p for p in poles if p.imag == 0 and p is not fast]
    parts = [f'<p>The velocity step response of G2 is a sum of one exponential mode per pole plus the final value '
             f'G2(0) = {fmt(f["G2_dc_gain"])} m/s per volt. The poles set the shape of each mode:</p><ul>']
    parts.append(f'<li><b>{fmt(fast)}</b>: the electrical (armature L/R) pole, time constant '
                 f'{fmt(1 / abs(fast.real), 3)} s; it is over within a millisecond and only rounds the very start '
                 f'(the current builds up almost instantly).</li>')
    for p in real_slow:
        parts.append(f'<li><b>{fmt(p)}</b>: a real, non-oscillating mode, time constant {fmt(1 / abs(p.real), 3)} s '
                     f'(the motor&rsquo;s back-EMF and viscous damping bringing the whole chain to its terminal speed).</li>')
    for p in oscillatory:
        zeta = -p.real / abs(p)
        which = 'the spring mode' if len(oscillatory) == 1 else 'a spring mode'
        parts.append(f'<li><b>{fmt(p)}</b> and its conjugate: {which}, the carts oscillating against each '
                     f'other at {fmt(p.imag, 4)} rad/s ({fmt(p.imag / 2 / math.pi, 3)} Hz) with damping ratio '
                     f'{fmt(zeta, 3)}; its envelope decays as exp({fmt(p.real, 4)} t), time constant '
                     f'{fmt(1 / abs(p.real), 3)} s. This mode gives the overshoot and ripple.</li>')
    parts.append('</ul><p>All poles are in the open left half plane, so the velocity settles to a constant: the '
                 'position (G1 = G2/s) then ramps, which is the free integrator of G1.</p>')
    return ''.join(parts)


def velocity_step_responses(ctx: ReportContext, t_end: float = 2.0, n: int = 2001) -> dict:
    """Unit-volt velocity step of the passive cart three ways (m/s): analytic (partial fractions),
    numerical integration of the state-space model (scipy Radau), and the discrete rig (1 kHz,
    exact ZOH, 12-bit D/A), the latter scaled to 1 V by the voltage the D/A actually applied."""
    from scipy import signal
    from scipy.integrate import solve_ivp
    from flexcart_plant import model
    num, den = ctx.g2
    t = np.linspace(0.0, t_end, n)
    # Analytic: Y(s) = G2(s)/s = sum r_i/(s - p_i) -> y(t) = sum r_i exp(p_i t).
    r, p, k = signal.residue(num, np.polymul(den, [1.0, 0.0]))
    analytic = np.real(sum(ri * np.exp(pi * t) for ri, pi in zip(r, p)))
    A, B = model.plant_matrices(ctx.params)
    nc = ctx.params.n_carts
    sol = solve_ivp(lambda _t, x: A @ x + B[:, 0], (0.0, t_end), np.zeros(A.shape[0]), method='Radau',
                    t_eval=t, rtol=1e-10, atol=1e-12, jac=lambda _t, x: A)
    simulated = sol.y[2 * nc - 1]
    out = {'t': t, 'analytic': analytic, 'simulated': simulated, 'rig': None}
    try:
        from flexcart_plant.rig import Rig
    except ImportError:
        return out
    start = -0.45 * ctx.params.travel
    rig = Rig(ctx.params, dt=0.001, initial_position=start)
    steps = int(round(t_end / rig.dt))
    tr, vr = [0.0], [0.0]
    applied = None
    for _ in range(steps):
        rig.step(1.0)
        st = rig.state()
        applied = st.voltage
        if st.at_end_stop.any():
            break
        tr.append(st.time)
        vr.append(st.velocity[-1])
    out['rig'] = (np.array(tr), np.array(vr) / applied, applied)
    return out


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


@section('p1-stepinfo', 'Q2 &mdash; stepinfo of the velocity step response, and the pole that sets the settling time')
def section_stepinfo(ctx: ReportContext) -> str:
    f = ctx.facts
    si = f['G2_stepinfo']
    d = f['dominant_pole']
    units = {'RiseTime': 's', 'SettlingTime': 's', 'SettlingMin': 'm/s', 'SettlingMax': 'm/s', 'Overshoot': '%',
             'Undershoot': '%', 'Peak': 'm/s', 'PeakTime': 's'}
    rows = [[k, fmt(si[k]), units[k]] for k in units]
    modes = step_modes(*ctx.g2)
    mrows = [[fmt(m['pole'], 6) + (' (&plusmn;j pair)' if m['pole'].imag else ''), fmt(m['amplitude'], 4),
              fmt(m['time_constant'], 4), fmt(m['time_below_2pct'], 4)] for m in modes]
    setter = modes[0]
    return (f'<p>Unit step of Va (1 V), output the passive-cart velocity (G2), MATLAB stepinfo conventions '
            f'(2 % band, 10&ndash;90 % rise).</p>' + table(['metric', 'value', 'unit'], rows, 'num') +
            f'<p><b>Dominant pole: {fmt(d["pole"])}</b> (and its conjugate) &mdash; of the poles of G2 it has the '
            f'smallest |Re|, so its envelope exp(Re&middot;t) is the last to decay: time constant 1/|Re| = '
            f'{fmt(d["time_constant"], 4)} s; 4/|Re| = {fmt(d["settling_time_2pct_estimate"], 4)} s is when an '
            f'envelope of full amplitude would fall below 2 %. Each mode&rsquo;s actual amplitude (its residue in '
            f'the step response, relative to the final value) refines this:</p>'
            + table(['pole', 'amplitude / final value', '1/|Re| (s)', 'below 2 % after (s)'], mrows, 'num') +
            f'<p>The mode of <b>{fmt(setter["pole"])}</b> is the last to fall inside the 2 % band '
            f'(its envelope after {fmt(setter["time_below_2pct"], 4)} s): it sets the settling time. The measured '
            f'settling time, {fmt(si["SettlingTime"], 4)} s, is the last time a crest of that oscillation leaves the '
            f'band, a little before its envelope does. The other modes are inside the band earlier.</p>')


@section('p1-simulation', 'Q3 &mdash; velocity step response: simulated vs analytic')
def section_simulation(ctx: ReportContext) -> str:
    plt = _plt()
    resp = velocity_step_responses(ctx)
    t, ya, ys = resp['t'], resp['analytic'], resp['simulated']
    diff = float(np.max(np.abs(ys - ya)))
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, gridspec_kw={'height_ratios': [3, 1]})
    ax.plot(t, ya, lw=2.5, label='analytic (partial fractions of G2/s)')
    ax.plot(t, ys, '--', lw=1.5, label='simulated (state space, Radau ODE solver)')
    text = ''
    if resp['rig'] is not None:
        tr, vr, applied = resp['rig']
        ax.plot(tr, vr, ':', lw=1.5, label=f'discrete rig, 1 kHz ZOH (D/A gave {applied:.5f} V, scaled to 1 V)')
        ya_r = np.interp(tr, t, ya)
        text = (f' The discrete rig (flexcart_plant.rig: exact ZOH at 1 kHz, 12-bit D/A, scaled by the voltage the D/A '
                f'applied) differs from the analytic curve by at most {fmt(np.max(np.abs(vr - ya_r)), 3)} m/s '
                f'over {fmt(tr[-1], 3)} s.')
    si = ctx.facts['G2_stepinfo']
    ax.axhline(ctx.facts['G2_dc_gain'], color='k', lw=0.5)
    ax.axvline(si['SettlingTime'], color='gray', lw=0.8, ls='-.', label=f'settling time {si["SettlingTime"]:.3f} s')
    ax.set_ylabel('passive cart velocity (m/s)')
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax2.plot(t, ys - ya)
    ax2.set_ylabel('simulated &minus; analytic'.replace('&minus;', '-'))
    ax2.set_xlabel('time (s)')
    ax2.grid(alpha=0.3)
    return (f'<p>Both curves are a 1 V step of Va. Largest difference between the numerical simulation and the '
            f'analytic solution: <b>{fmt(diff, 3)} m/s</b> (final value {fmt(ctx.facts["G2_dc_gain"])} m/s).{text}</p>'
            + figure_html(fig, 'Passive-cart velocity for a 1 V step'))


@section('p1-energy', 'Q4 &mdash; do the poles dissipate energy?')
def section_energy(ctx: ReportContext) -> str:
    f = ctx.facts
    e = f['energy']
    rows = [[fmt(r['pole'], 6), esc(r['role']), '&mdash;' if r['role'] == 'rigid-body' else fmt(2 * r['pole'][0], 5)]
            for r in f['pole_details_G1']]
    verdict = ('Yes: every pole except the one at s = 0 has a negative real part' if e['dissipative_except_rigid_body']
               else f'No: {e["unstable_poles"]} pole(s) have Re &ge; 0')
    return (f'<p><b>{verdict}.</b> A mode exp(p t) carries energy proportional to |exp(p t)|&sup2; = exp(2 Re(p) t): '
            f'with Re(p) &lt; 0 the friction (B1, B2, Bf, Bm) and the armature resistance take energy out of it. '
            f'The pole at 0 of G1 is the rigid-body translation of the whole chain (the integrator from velocity to '
            f'position): no spring ties the carts to the ground, so a displaced chain stores no energy; that mode '
            f'is marginal &mdash; neither stores nor dissipates. It is cancelled in G2.</p>'
            + table(['pole of G1', 'kind', 'energy decay rate 2&middot;Re(p) (1/s)'], rows, 'num'))


@section('p1-bonus', 'Bonus &mdash; G1 and G2 derived symbolically, and the comparison with the seed')
def section_bonus(ctx: ReportContext) -> str:
    from flexcart_plant import model, symbolic
    p = ctx.params
    parts = []
    if p.n_carts <= 3:
        text = symbolic.formula_text(p.n_carts)
        num_s, den_s = symbolic.numeric_coefficients(p)
        num, den = ctx.g1
        agreement = max(np.max(np.abs(np.array(num_s) / num - 1)),
                        np.max(np.abs(np.array(den_s[:-1]) / den[:-1] - 1)))
        parts.append('<p>sympy solves the Laplace-domain equations (unknowns Ia, &Theta;g, Fc, X1..Xn) by Cramer&rsquo;s '
                     'rule. Substituting the parameters reproduces the numerical G1 to a relative '
                     f'{fmt(agreement, 2)}.</p><pre>{esc(text)}</pre>')
    if p.n_carts == 2:
        cmp = model.seed_comparison(p)
        rows = [[k, fmt(c['derived'], 10), fmt(c['seed'], 10), f'{c["rel_error"]:+.2e}', f'{c["print_resolution"]:.1e}']
                for k, c in cmp['coefficients'].items()]
        parts.append('<h3>Against the seed&rsquo;s printed G1</h3>'
                     f'<p>Physical derivation (every term kept): max relative coefficient error '
                     f'<b>{cmp["max_rel_error"]:.3e}</b>. The numerator matches to print precision; the denominator '
                     f'does not.</p>' + table(['coefficient', 'derived', 'seed', 'relative error',
                                              'print resolution (0.005/|seed|)'], rows, 'num'))
        trows = []
        for r in model.seed_interpretation_table(p):
            errs = ' '.join(f'{k} {c["rel_error"]:+.1e}' for k, c in r['coefficients'].items())
            trows.append([esc(r['interpretation']), esc(r['description']), f'{r["max_rel_error"]:.2e}',
                          'yes' if r['within_print_precision'] else 'no', esc(errs)])
        best = model.seed_interpretation_table(p)[0]
        parts.append('<p>Readings of the parameters tried (each a change of the parameters in the same derivation), '
                     f'best first. <b>{esc(best["interpretation"])}</b>: {esc(best["description"])} &mdash; every '
                     f'coefficient within half a unit of the seed&rsquo;s last printed digit '
                     f'(max {best["max_rel_error"]:.1e}). The seed&rsquo;s G1 therefore omits the passive '
                     f'cart&rsquo;s viscous friction; this report keeps it.</p>'
                     + table(['reading', 'what it changes', 'max rel. error', 'within print precision',
                              'per-coefficient errors'], trows, 'num'))
    return ''.join(parts)


# ---------------------------------------------------------------------------------------------
# Part 2: the closed loop (closedloop.py, scan.py: helper B; simulate.py: helper C)

def _require(module: str):
    import importlib
    try:
        return importlib.import_module(f'flexcart_tools.{module}')
    except ModuleNotFoundError as exc:
        if exc.name == f'flexcart_tools.{module}':
            raise SectionUnavailable(f'needs flexcart_tools.{module}, which is not in this build') from None
        raise


def chosen_gains(ctx: ReportContext) -> tuple[float, float, str]:
    """(Kp, Kd, how they were chosen): the user's, else the scan's best feasible pair."""
    if ctx.kp is not None and ctx.kd is not None:
        return ctx.kp, ctx.kd, 'given on the command line'
    try:
        result = scan_result(ctx)
    except SectionUnavailable:
        raise SectionUnavailable('no gains: pass --kp and --kd (the gain-plane scan that would pick them is '
                                 'not in this build)') from None
    best = result.best_feasible()
    if best is None:
        raise SectionUnavailable('no gains: the scan found no feasible pair; pass --kp and --kd')
    return best[0], best[1], 'the feasible pair of the scan with the shortest settling time'


def scan_result(ctx: ReportContext):
    """The gain-plane scan (flexcart_tools.scan) over ctx.scan_kp x ctx.scan_kd, computed once."""
    scan = _require('scan')
    if 'scan' not in ctx.cache:
        num, den = ctx.g1
        ctx.cache['scan'] = scan.scan_gain_plane(num, den, np.linspace(*ctx.scan_kp[:2], int(ctx.scan_kp[2])),
                                                 np.linspace(*ctx.scan_kd[:2], int(ctx.scan_kd[2])),
                                                 tau=ctx.tau, form=ctx.form)
    return ctx.cache['scan']


def _grid_text(r) -> str:
    return (f'Kp &isin; [{fmt(r.kp_values[0])}, {fmt(r.kp_values[-1])}] V/m &times; Kd &isin; '
            f'[{fmt(r.kd_values[0])}, {fmt(r.kd_values[-1])}] V&middot;s/m, {r.kp_values.size} &times; '
            f'{r.kd_values.size} = {r.stable.size} points (steps {fmt(r.kp_values[1] - r.kp_values[0], 4)} V/m, '
            f'{fmt(r.kd_values[1] - r.kd_values[0], 4)} V&middot;s/m)')


def _map_figure(r, code, colors, labels, title, mark=None) -> str:
    plt = _plt()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch
    fig, ax = plt.subplots(figsize=(8, 4.8))
    dkp = (r.kp_values[1] - r.kp_values[0]) / 2
    dkd = (r.kd_values[1] - r.kd_values[0]) / 2
    extent = [r.kp_values[0] - dkp, r.kp_values[-1] + dkp, r.kd_values[0] - dkd, r.kd_values[-1] + dkd]
    ax.imshow(code.T, origin='lower', extent=extent, aspect='auto', interpolation='nearest',
              cmap=ListedColormap(colors), vmin=0, vmax=len(colors) - 1)
    handles = [Patch(color=c, label=l) for c, l in zip(colors, labels)]
    if mark is not None:
        handles += ax.plot(mark[0], mark[1], 'r*', ms=14, label=mark[2])
    ax.legend(handles=handles, loc='upper left', fontsize=8)
    ax.set_xlabel('Kp (V/m)')
    ax.set_ylabel('Kd (V s/m)')
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.2)
    return figure_html(fig, title)


def _region_extent(mask, r) -> str:
    if not mask.any():
        return 'none'
    i, j = np.nonzero(mask)
    return (f'Kp from {fmt(r.kp_values[i].min())} to {fmt(r.kp_values[i].max())} V/m, Kd from '
            f'{fmt(r.kd_values[j].min())} to {fmt(r.kd_values[j].max())} V&middot;s/m')


@section('p2-stability', 'Part 2 &mdash; stability over the gain plane')
def section_stability(ctx: ReportContext) -> str:
    r = scan_result(ctx)
    stable = r.stable
    kp_stable = r.kp_values[np.any(stable, axis=1)]
    kp_note = ''
    if kp_stable.size:
        kp_note = (f' Every stable point has Kp &gt; 0 (smallest stable Kp on the grid: {fmt(kp_stable.min())} V/m): '
                   f'the constant term of the characteristic polynomial is Kp&middot;b0, and a Hurwitz polynomial '
                   f'needs every coefficient positive; with Kp = 0 the free integrator of G1 stays a closed-loop '
                   f'pole at 0.') if kp_stable.min() > 0 else ''
    return (f'<p>Scan of {_grid_text(r)}, {esc(r.form)} PD, &tau; = {fmt(r.tau)} s. A point is stable when every '
            f'closed-loop pole has Re &lt; 0. <b>{r.stable_count} of {r.stable.size} points are stable</b> '
            f'({fmt(100 * r.stable_count / r.stable.size, 3)} %), spanning {_region_extent(stable, r)}.{kp_note}</p>'
            + _map_figure(r, stable.astype(int), ['#d9d9d9', '#41ab5d'], ['unstable', 'stable'],
                          f'Closed-loop stability: {r.stable_count} of {r.stable.size} points stable'))


def _surface_figure(r, values, zlabel, title, clip) -> str:
    plt = _plt()
    KP, KD = np.meshgrid(r.kp_values, r.kd_values, indexing='ij')
    v = np.where(r.stable, values, np.nan)
    v = np.where(v > clip, np.nan, v)
    if r.stable.any():
        # Crop to the stable region's bounding box (plus one grid line) so the surface fills the axes.
        i, j = np.nonzero(r.stable)
        si = slice(max(i.min() - 1, 0), i.max() + 2)
        sj = slice(max(j.min() - 1, 0), j.max() + 2)
        KP, KD, v = KP[si, sj], KD[si, sj], v[si, sj]
    fig = plt.figure(figsize=(8, 5.8))
    ax = fig.add_subplot(projection='3d')
    ax.plot_surface(KP, KD, np.ma.masked_invalid(v), cmap='viridis', linewidth=0, antialiased=False,
                    vmin=np.nanmin(v) if np.isfinite(v).any() else 0, vmax=np.nanmax(v) if np.isfinite(v).any() else 1)
    ax.set_xlabel('Kp (V/m)')
    ax.set_ylabel('Kd (V s/m)')
    ax.set_zlabel(zlabel)
    ax.set_title(title, fontsize=10)
    ax.view_init(elev=28, azim=-125)
    return figure_html(fig, title)


@section('p2-surfaces', 'Part 2 &mdash; settling time and overshoot over the stable region (3-D)')
def section_surfaces(ctx: ReportContext) -> str:
    r = scan_result(ctx)
    ts = np.where(r.stable, r.settling_time, np.nan)
    os_ = np.where(r.stable, r.overshoot, np.nan)
    i_ts = np.unravel_index(int(np.nanargmin(ts)), ts.shape) if np.isfinite(ts).any() else None
    facts = ''
    if i_ts is not None:
        facts = (f'<p>Over the stable points: settling time from {fmt(np.nanmin(ts), 4)} s (at Kp = '
                 f'{fmt(r.kp_values[i_ts[0]])}, Kd = {fmt(r.kd_values[i_ts[1]])}) to {fmt(np.nanmax(ts), 4)} s; '
                 f'overshoot from {fmt(np.nanmin(os_), 4)} % to {fmt(np.nanmax(os_), 4)} %. Near the stability boundary '
                 f'a closed-loop pole approaches the imaginary axis, so both grow without bound there; the plots clip '
                 f'them (settling time at 20 s, overshoot at 100 %) to keep the useful region readable. Exact metrics '
                 f'(MATLAB stepinfo definitions) at every point; {r.fallback_count} point(s) needed the per-point '
                 f'exact stepinfo instead of the batched evaluation.</p>')
    return (facts + _surface_figure(r, r.settling_time, 'settling time (s)',
                                    'Settling time (2 % band) over the stable region, clipped at 20 s', 20.0)
            + _surface_figure(r, r.overshoot, 'overshoot (%)', 'Overshoot over the stable region, clipped at 100 %', 100.0))


@section('p2-feasible', 'Part 2 &mdash; the feasible region (all three requirements)')
def section_feasible(ctx: ReportContext) -> str:
    r = scan_result(ctx)
    code = np.where(r.feasible, 3, np.where(r.stable, 1, 0))
    # Split the stable-but-infeasible points by the first failing requirement, for the map.
    from .closedloop import SPEC_OVERSHOOT, SPEC_SETTLING_TIME
    slow = r.stable & ~r.feasible & ~(r.settling_time < SPEC_SETTLING_TIME)
    high = r.stable & ~r.feasible & ~slow & ~(r.overshoot < SPEC_OVERSHOOT)
    code = np.where(slow, 1, np.where(high, 2, code))
    best = r.best_feasible()
    try:
        kp, kd, _ = chosen_gains(ctx)
        mark = (kp, kd, f'chosen: Kp = {kp:g}, Kd = {kd:g}')
    except SectionUnavailable:
        mark = None
    n_slow, n_high = int(slow.sum()), int(high.sum())
    text = (f'<p>Feasible = stable, settling time &lt; 5 s, overshoot &lt; 10 % and |e<sub>ss</sub>| &lt; 5 %. The '
            f'steady-state error is 0 at every stable point (final value theorem, above), so the feasible region is '
            f'the stable region minus the points that settle too slowly ({n_slow}) or overshoot too much '
            f'({n_high} more). <b>{r.feasible_count} of {r.stable.size} points are feasible</b>: '
            f'{_region_extent(r.feasible, r)}.')
    if best is not None:
        text += (f' Shortest settling time among them: Kp = {fmt(best[0])} V/m, Kd = {fmt(best[1])} V&middot;s/m '
                 f'(settling {fmt(best[2], 4)} s, overshoot {fmt(best[3], 4)} %).')
    text += '</p>'
    return text + _map_figure(r, code, ['#d9d9d9', '#fdae6b', '#9ecae1', '#238b45'],
                              ['unstable', 'stable, settling time >= 5 s', 'stable, overshoot >= 10 %', 'feasible'],
                              f'Feasible region: {r.feasible_count} points', mark)


def closed_loop_for(ctx: ReportContext, kp: float, kd: float):
    from .closedloop import closed_loop
    key = ('cl', kp, kd, ctx.tau, ctx.form)
    if key not in ctx.cache:
        num, den = ctx.g1
        ctx.cache[key] = closed_loop(num, den, kp, kd, tau=ctx.tau, form=ctx.form)
    return ctx.cache[key]


def _controller_html(ctx: ReportContext) -> str:
    if ctx.form == 'filtered-derivative':
        return f'C(s) = Kp + Kd s/(&tau; s + 1), &tau; = {fmt(ctx.tau)} s'
    return f'C(s) = (Kp + Kd s)/(&tau; s + 1), &tau; = {fmt(ctx.tau)} s'


@section('p2-closed-loop', 'Part 2 &mdash; the closed-loop transfer function with the PD')
def section_closed_loop(ctx: ReportContext) -> str:
    _require('closedloop')
    from .closedloop import controller_coefficients
    kp, kd, how = chosen_gains(ctx)
    cl = closed_loop_for(ctx, kp, kd)
    cn, cd = controller_coefficients(kp, kd, ctx.tau, ctx.form)
    poles = sorted(cl.poles, key=lambda p: (-p.real, -p.imag))
    rows = [[fmt(p, 7), fmt(1 / abs(p.real), 4) if p.real != 0 else '&infin;', fmt(abs(p), 5),
             fmt(-p.real / abs(p), 3) if p != 0 else '&mdash;'] for p in poles]
    return (f'<p>Unity feedback on the passive-cart position (H = 1), {_controller_html(ctx)}. With '
            f'C = Cn/Cd and G1 = Gn/Gd the closed loop is</p>'
            f'<p><b>T(s) = Y(s)/R(s) = C G1/(1 + C G1) = Cn Gn / (Cd Gd + Cn Gn)</b></p>'
            f'<p>Gains ({esc(how)}): <b>Kp = {fmt(kp)} V/m, Kd = {fmt(kd)} V&middot;s/m</b>. '
            f'Cn = {poly_html(cn)}, Cd = {poly_html(cd)}.</p>'
            f'<p>T(s) = ({poly_html(cl.num)}) / ({poly_html(cl.den)})</p>'
            f'<p>Closed-loop poles ({"all in the left half plane: stable" if cl.stable else "NOT all in the left half plane: unstable"}):</p>'
            + table(['pole', '1/|Re| (s)', '|p| (rad/s)', 'damping ratio'], rows, 'num'))


@section('p2-sse', 'Part 2 &mdash; steady-state error by the final value theorem')
def section_sse(ctx: ReportContext) -> str:
    _require('closedloop')
    kp, kd, _ = chosen_gains(ctx)
    cl = closed_loop_for(ctx, kp, kd)
    gn, gd = ctx.g1
    return (f'<p>For a unit step R(s) = 1/s the error is E(s) = R(s)/(1 + C(s) G1(s)), so by the final value theorem '
            f'(valid because the closed loop is stable) e<sub>ss</sub> = lim<sub>s&rarr;0</sub> s E(s) = '
            f'Cd(0) Gd(0) / (Cd(0) Gd(0) + Cn(0) Gn(0)). G1 has the free integrator of the rigid-body mode: '
            f'Gd(0) = {fmt(gd[-1])} exactly, while Cn(0) Gn(0) = Kp &middot; b0 = {fmt(kp)} &times; {fmt(gn[-1])} '
            f'&ne; 0. Hence <b>e<sub>ss</sub> = 0</b> for every stabilizing gain pair with Kp &ne; 0 (the plant is '
            f'type 1; the PD adds no pole at 0 and needs none). For the chosen gains the closed loop '
            + (f'gives e<sub>ss</sub> = 1 &minus; T(0) = <b>{fmt(cl.sse)}</b>, inside the 5 % requirement.</p>'
               if cl.stable else 'is <b>unstable</b>: the final value theorem does not apply and there is no '
                                 'steady state.</p>'))


def simulations_for(ctx: ReportContext, kp: float, kd: float, duration: float = 10.0) -> dict:
    """{'linear': SimResult, 'rig': SimResult} of a ctx.step_size step with the chosen gains."""
    simulate = _require('simulate')
    key = ('sim', kp, kd, ctx.tau, ctx.form, ctx.step_size, duration)
    if key not in ctx.cache:
        ctx.cache[key] = {fid: simulate.simulate(ctx.params, kp, kd, setpoint=ctx.step_size, duration=duration,
                                                 fidelity=fid, tau=ctx.tau, pd_form=ctx.form)
                          for fid in ('linear', 'rig')}
    return ctx.cache[key]


def _spec_row(name: str, info: dict, sse: float) -> list:
    from .closedloop import SPEC_OVERSHOOT, SPEC_SETTLING_TIME, SPEC_SSE
    ts, os_ = info['SettlingTime'], info['Overshoot']
    ok = (math.isfinite(ts) and ts < SPEC_SETTLING_TIME, math.isfinite(os_) and os_ < SPEC_OVERSHOOT,
          math.isfinite(sse) and abs(sse) < SPEC_SSE)
    mark = lambda good: '<b style="color:#1b5e20">meets</b>' if good else '<b style="color:#b71c1c">fails</b>'
    return [name, f'{fmt(ts, 4)} s ({mark(ok[0])})', f'{fmt(os_, 4)} % ({mark(ok[1])})',
            f'{fmt(100 * sse, 3)} % ({mark(ok[2])})', 'yes' if all(ok) else 'no']


@section('p2-simulation', 'Part 2 &mdash; the chosen gains meet the requirements (simulation)')
def section_simulation_closed(ctx: ReportContext) -> str:
    _require('closedloop')
    kp, kd, how = chosen_gains(ctx)
    cl = closed_loop_for(ctx, kp, kd)
    sims = simulations_for(ctx, kp, kd)
    lin, rig = sims['linear'], sims['rig']
    rows = [_spec_row('closed-loop TF (exact stepinfo, final value theorem)', cl.stepinfo, cl.sse if cl.stable else math.nan),
            _spec_row(f'linear loop simulation (continuous PD, no saturation), {fmt(ctx.step_size)} m step',
                      lin.stepinfo(), lin.sse),
            _spec_row('rig simulation (500 Hz discrete PD, 12-bit D/A, &plusmn;5 V clamp, encoder counts)',
                      rig.stepinfo(), rig.sse)]
    rig_notes = []
    if rig.saturated:
        rig_notes.append(f'the PD asks for up to {fmt(rig.peak_command, 4)} V, more than the &plusmn;'
                         f'{fmt(rig.voltage_limit)} V the amplifier delivers, so the rig run saturates')
    if rig.over_current:
        rig_notes.append(f'the motor current peaks at {fmt(rig.peak_current, 3)} A, above the recommended '
                         f'{fmt(rig.max_current)} A')
    if rig.reached_end_stop:
        rig_notes.append('a cart reached an end stop')
    notes = ('<p>On the rig: ' + '; '.join(rig_notes) + '.</p>') if rig_notes else \
        '<p>On the rig the voltage stays within its limit and the current within its recommended maximum.</p>'
    return (f'<p>Kp = {fmt(kp)} V/m, Kd = {fmt(kd)} V&middot;s/m ({esc(how)}), {_controller_html(ctx)}; '
            f'step of {fmt(ctx.step_size)} m on the passive cart from rest at the centre, 10 s. Requirements: '
            f'settling time &lt; 5 s, overshoot &lt; 10 %, steady-state error &lt; 5 %.</p>'
            + table(['model', 'settling time', 'overshoot', 'steady-state error', 'all met'], rows) + notes)


def _signals_figure(result, title: str) -> str:
    plt = _plt()
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    t = result.t
    n = result.position.shape[1]
    for i in range(n):
        label = 'active cart' if i == 0 else ('passive cart (controlled)' if i == n - 1 else f'cart {i}')
        axes[0].plot(t, result.position[:, i], label=label)
    axes[0].axhline(result.target, color='k', ls=':', lw=0.8, label='target')
    axes[0].set_ylabel('position (m)')
    style = dict(drawstyle='steps-pre') if result.fidelity == 'rig' else {}
    if result.unsaturated_command is not None:
        axes[1].plot(t, result.unsaturated_command, color='0.6', lw=0.8, drawstyle='steps-post',
                     label='PD output before the clamp')
    axes[1].plot(t, result.voltage, label='motor voltage', **style)
    for sign in (1, -1):
        axes[1].axhline(sign * result.voltage_limit, color='r', ls='--', lw=0.8)
        axes[2].axhline(sign * result.max_current, color='r', ls='--', lw=0.8)
    lim = min(max(1.2 * result.voltage_limit, 1.1 * result.peak_voltage), 3 * result.voltage_limit)
    axes[1].set_ylim(-lim, lim)
    axes[1].set_ylabel('voltage (V)')
    axes[2].plot(t, result.current)
    axes[2].set_ylabel('current (A)')
    axes[3].plot(t, result.power)
    axes[3].set_ylabel('power (W)')
    axes[3].set_xlabel('time (s)')
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[1].legend(fontsize=8)
    ts = result.stepinfo()['SettlingTime']
    # The interesting part is the transient: show about three settling times of it.
    axes[0].set_xlim(0.0, float(min(t[-1], max(2.0, 3.0 * ts))) if math.isfinite(ts) else float(t[-1]))
    fig.suptitle(title)
    fig.tight_layout()
    return figure_html(fig, title)


@section('p2-signals', 'Part 2 &mdash; control voltage, motor current and motor power')
def section_signals(ctx: ReportContext) -> str:
    kp, kd, _ = chosen_gains(ctx)
    sims = simulations_for(ctx, kp, kd)
    rows = []
    for name, r in (('linear loop', sims['linear']), ('rig', sims['rig'])):
        energy = float(np.sum(0.5 * (r.power[1:] + r.power[:-1]) * np.diff(r.t)))
        rows.append([name, fmt(r.peak_voltage, 4), fmt(r.peak_current, 4), fmt(r.peak_power, 4), fmt(energy, 4)])
    return ('<p>Motor power = voltage &times; current (W) at the motor terminals. The linear loop has no voltage '
            'limit (it shows what the PD asks for); the rig clamps at &plusmn;' + fmt(ctx.params.voltage_limit)
            + ' V.</p>' + table(['model', 'peak |voltage| (V)', 'peak |current| (A)', 'peak |power| (W)',
                                 'electrical energy delivered (J)'], rows, 'num')
            + _signals_figure(sims['rig'], f'Rig simulation: Kp = {kp:g} V/m, Kd = {kd:g} V s/m, {ctx.step_size:g} m step')
            + _signals_figure(sims['linear'], f'Linear loop: Kp = {kp:g} V/m, Kd = {kd:g} V s/m, {ctx.step_size:g} m step'))


# ---------------------------------------------------------------------------------------------
# Q5: longer chains (flexcart_tools.chain)

def chain_study_for(ctx: ReportContext):
    """The N-cart study (flexcart_tools.chain) over ctx.chain_carts on ctx.chain_kp x ctx.chain_kd, once."""
    chain = _require('chain')
    if 'chain' not in ctx.cache:
        from flexcart_plant.params import ParamsError
        try:
            ctx.cache['chain'] = chain.chain_study(ctx.params, ctx.chain_carts, chain.grid(ctx.chain_kp),
                                                   chain.grid(ctx.chain_kd), tau=ctx.tau, form=ctx.form)
        except ParamsError as exc:
            raise SectionUnavailable(f'the chains cannot be built from these parameters ({exc})') from None
    return ctx.cache['chain']


def _trend(values, down: str, up: str) -> str:
    """`down` if values strictly decrease, `up` if they strictly increase, else 'changes'."""
    pairs = list(zip(values, values[1:]))
    if pairs and all(b < a for a, b in pairs):
        return down
    if pairs and all(b > a for a, b in pairs):
        return up
    return 'changes'


def _range_html(rng, unit: str) -> str:
    return '&mdash;' if rng is None else f'{fmt(rng["min"], 4)} &hellip; {fmt(rng["max"], 4)} {unit}'


def _approach_html(a) -> str:
    if a is None:
        return 'none'
    return (f'{fmt(a["value"], 4)} (Kp = {fmt(a["kp"], 4)}, Kd = {fmt(a["kd"], 3)}; Ts {fmt(a["settling_time"], 4)} s, '
            f'OS {fmt(a["overshoot"], 3)} %)')


def _chain_regions_figure(study) -> str:
    plt = _plt()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch
    from .closedloop import SPEC_OVERSHOOT, SPEC_SETTLING_TIME
    cases = study.cases
    fig, axes = plt.subplots(1, len(cases), figsize=(4.2 * len(cases), 4.2), sharey=True, squeeze=False)
    colors = ['#d9d9d9', '#fdae6b', '#9ecae1', '#238b45']
    first = cases[0].scan
    kp_all = first.kp_values[np.any(np.logical_or.reduce([c.scan.stable for c in cases]), axis=1)]
    for ax, c in zip(axes[0], cases):
        r = c.scan
        slow = r.stable & ~r.feasible & ~(r.settling_time < SPEC_SETTLING_TIME)
        high = r.stable & ~r.feasible & ~slow & ~(r.overshoot < SPEC_OVERSHOOT)
        code = np.where(r.feasible, 3, np.where(slow, 1, np.where(high, 2, 0)))
        dkp = (r.kp_values[1] - r.kp_values[0]) / 2
        dkd = (r.kd_values[1] - r.kd_values[0]) / 2
        ax.imshow(code.T, origin='lower', aspect='auto', interpolation='nearest', cmap=ListedColormap(colors),
                  vmin=0, vmax=3, extent=[r.kp_values[0] - dkp, r.kp_values[-1] + dkp,
                                          r.kd_values[0] - dkd, r.kd_values[-1] + dkd])
        if c is not cases[0] and first.stable.any() and not first.stable.all():
            ax.contour(first.kp_values, first.kd_values, first.stable.T.astype(float), levels=[0.5],
                       colors='k', linestyles='--', linewidths=1.0)
        if c.best is not None:
            ax.plot(c.best[0], c.best[1], 'r*', ms=11)
        if kp_all.size:
            span = kp_all.max() - kp_all.min()
            ax.set_xlim(kp_all.min() - 0.08 * span - dkp, kp_all.max() + 0.08 * span + dkp)
        ax.set_title(f'N = {c.n_carts}: {c.stable_count} stable, {c.feasible_count} feasible', fontsize=10)
        ax.set_xlabel('Kp (V/m)')
        ax.grid(alpha=0.2)
    axes[0][0].set_ylabel('Kd (V s/m)')
    handles = [Patch(color=col, label=lab) for col, lab in
               zip(colors, ['unstable', 'stable, Ts >= 5 s', 'stable, OS >= 10 %', 'feasible'])]
    handles += axes[0][0].plot([], [], 'r*', ms=11, label='best feasible (shortest Ts)')
    handles += axes[0][0].plot([], [], 'k--', label=f'stable boundary for N = {cases[0].n_carts}')
    fig.legend(handles=handles, loc='lower center', ncol=3, fontsize=8, bbox_to_anchor=(0.5, -0.06))
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return figure_html(fig, 'Stable and feasible regions of the PD on the last cart, side by side '
                            '(Kp axis cropped to where any chain is stable)')


def _chain_pole_zero_figure(study) -> str:
    plt = _plt()
    cases = study.cases
    fig, axes = plt.subplots(1, len(cases), figsize=(4.2 * len(cases), 4.0), sharey=True, squeeze=False)
    for ax, c in zip(axes[0], cases):
        shown = np.array([p for p in c.poles if p.real > -100])
        ax.scatter(shown.real, shown.imag, marker='x', s=60, color='C0', label='poles')
        if c.zeros.size:
            ax.scatter(c.zeros.real, c.zeros.imag, marker='o', s=80, facecolors='none', edgecolors='C1',
                       label='zeros')
            if c.zeros.size > 1:
                ax.annotate(f'x{c.zeros.size}', (c.zeros[0].real, 0), textcoords='offset points', xytext=(4, 8),
                            fontsize=9, color='C1')
        ax.axvline(0, color='k', lw=0.6)
        ax.axhline(0, color='k', lw=0.6)
        ax.set_xlim(-80, 5)
        ax.set_title(f'N = {c.n_carts} (armature pole {c.armature_pole.real:.1f} off scale)', fontsize=9)
        ax.set_xlabel('Re (1/s)')
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel('Im (rad/s)')
    axes[0][0].legend(fontsize=8, loc='upper left')
    fig.tight_layout()
    return figure_html(fig, 'Open-loop pole-zero maps of G1 = X_last/Va for each chain length (x: poles, o: zeros)')


@section('q5-chains', 'Q5 &mdash; longer chains: actuate the first cart, control the last')
def section_chains(ctx: ReportContext) -> str:
    study = chain_study_for(ctx)
    cases = study.cases
    ns = [c.n_carts for c in cases]
    head = ['quantity'] + [f'N = {n}' for n in ns]
    r0 = cases[0].scan
    grid_text = _grid_text(r0)
    last = cases[-1].params

    def row(label, fn):
        return [label] + [fn(c) for c in cases]

    def springs(c):
        return '<br>'.join(f'{fmt(m["frequency"], 4)} rad/s, &zeta; = {fmt(m["damping_ratio"], 3)}'
                           for m in c.spring_modes) or 'none'

    def zeros(c):
        if not c.zeros.size:
            return 'none'
        values = sorted(set(round(float(z.real), 9) for z in c.zeros))
        return ', '.join(f'{fmt(v, 7)} (&times;{sum(round(float(z.real), 9) == v for z in c.zeros)})' for v in values)

    open_rows = [
        row('G1 order (denominator degree)', lambda c: str(c.order)),
        row('numerator degree', lambda c: str(c.numerator_degree)),
        row('relative degree; high-frequency phase', lambda c: f'{c.relative_degree}; {-90 * c.relative_degree}&deg;'),
        row('poles at s = 0 (system type)', lambda c: str(c.integrators)),
        row('armature pole (1/s)', lambda c: fmt(c.armature_pole, 8)),
        row('real mechanical pole (1/s)', lambda c: fmt(c.back_emf_pole, 5) if c.back_emf_pole is not None else 'none'),
        row('spring modes |p|, damping ratio', springs),
        row('dominant pole; 4/|Re| (s)', lambda c: f'{fmt(c.dominant_pole["pole"], 4)}; '
                                                   f'{fmt(c.dominant_pole["settling_time_2pct"], 3)}'),
        row('zeros (1/s)', zeros),
        row('constant coefficients of G1 (monic Gd): Gd(0); Gn(0)', lambda c: f'{fmt(c.den[-1])}; {fmt(c.num[-1], 6)}'),
        row('G2(0), terminal speed per volt ((m/s)/V)', lambda c: fmt(c.g2_dc_gain, 6)),
        row('phase crossover &omega;<sub>180</sub> (rad/s)', lambda c: fmt(c.w180, 4)),
        row('P-only gain limit 1/|G1(j&omega;<sub>180</sub>)| (V/m)', lambda c: fmt(c.p_gain_limit, 4)),
    ]

    def best(c):
        b = c.best
        return 'none' if b is None else (f'Kp = {fmt(b[0], 4)}, Kd = {fmt(b[1], 3)}: Ts {fmt(b[2], 4)} s, '
                                         f'OS {fmt(b[3], 3)} %')

    ref = {x['n_carts']: x for x in study.reference_results}

    def reference(c):
        x = ref.get(c.n_carts)
        if x is None:
            return '&mdash;'
        if not x['stable']:
            return 'unstable'
        return (f'Ts {fmt(x["settling_time"], 4)} s, OS {fmt(x["overshoot"], 4)} % '
                f'({"meets" if x["feasible"] else "fails"})')

    npts = r0.stable.size
    closed_rows = [
        row('stable points', lambda c: f'{c.stable_count} ({fmt(100 * c.stable_count / npts, 3)} %)'),
        row('stable Kp range', lambda c: _range_html(c.stable_ranges[0], 'V/m')),
        row('stable Kd range', lambda c: _range_html(c.stable_ranges[1], 'V&middot;s/m')),
        row('max |e<sub>ss</sub>| over the stable points (final value theorem)', lambda c: fmt(c.sse_max_abs)),
        row('feasible points', lambda c: f'{c.feasible_count} ({fmt(100 * c.feasible_count / npts, 3)} %)'),
        row('feasible Kp range', lambda c: _range_html(c.feasible_ranges[0], 'V/m')),
        row('feasible Kd range', lambda c: _range_html(c.feasible_ranges[1], 'V&middot;s/m')),
        row('best feasible pair (shortest settling time)', best),
        row('min Ts (s) among stable points with OS &lt; 10 %', lambda c: _approach_html(c.approach['min_settling_time'])),
        row('min OS (%) among stable points with Ts &lt; 5 s', lambda c: _approach_html(c.approach['min_overshoot'])),
        row('min of max(Ts/5 s, OS/10 %) (&lt; 1: meets)', lambda c: _approach_html(c.approach['min_spec_ratio'])),
    ]
    if study.reference_gains is not None:
        kp0, kd0 = study.reference_gains
        closed_rows.append(row(f'N = {ns[0]} best pair (Kp = {fmt(kp0, 4)}, Kd = {fmt(kd0, 3)}) on this chain', reference))

    # ---- the answer, from the numbers above
    a, z = cases[0], cases[-1]
    arm = [c.armature_pole.real for c in cases]
    arm_spread = (max(arm) - min(arm)) / abs(np.mean(arm))
    dc = [c.g2_dc_gain for c in cases]
    stays = []
    if all(c.integrators == 1 for c in cases):
        sse_zero = all(c.sse_max_abs == 0.0 for c in cases if c.stable_count)
        stays.append(f'<li><b>Type 1, zero steady-state error.</b> Every G1 has exactly one pole at s = 0 '
                     f'(Gd(0) = 0: no spring ties the chain to the ground) and Gn(0) &ne; 0, so by the final value '
                     f'theorem e<sub>ss</sub> = Cd(0)Gd(0)/(Cd(0)Gd(0) + Cn(0)Gn(0)) = 0 wherever the loop is stable'
                     + (' (max |e<sub>ss</sub>| over the stable points: 0 for every N)' if sse_zero else '')
                     + '. The 5 % requirement never binds; settling time and overshoot decide.</li>')
    stays.append(f'<li><b>The armature pole</b> stays at {fmt(np.mean(arm), 7)} 1/s (&asymp; &minus;Ra/La = '
                 f'{fmt(-ctx.params.armature_resistance / ctx.params.armature_inductance, 6)}; spread over N: '
                 f'{arm_spread:.1e} relative): the electrical time constant does not see the chain.</li>')
    from flexcart_plant import model
    _, b_motor, force = model.reflected_motor(z.params)
    back_emf = z.params.gear_ratio * z.params.backemf_constant / z.params.pinion_radius * force
    ra = z.params.armature_resistance
    stays.append(f'<li><b>The terminal speed per volt</b> G2(0) = {fmt(min(dc), 5)} &hellip; {fmt(max(dc), 5)} (m/s)/V. '
                 f'In steady motion the springs carry no load: G2(0) = F/(Ra&Sigma;B + Ke F) with F = N Kt/rg, '
                 f'Ke = N Kb/rg and &Sigma;B all viscous friction on the chain. The motor sets it: back-EMF '
                 f'Ke F = {fmt(back_emf, 4)} N&middot;s/m and reflected shaft friction Ra Bm N&sup2;/rg&sup2; = '
                 f'{fmt(ra * b_motor, 4)} N&middot;s/m, against Ra B = {fmt(ra * z.params.cart_friction[-1], 3)} '
                 f'N&middot;s/m added by each extra cart.</li>')
    zero_values = {round(float(q.real), 9) for c in cases for q in c.zeros}
    if all(c.zeros.size == c.n_carts - 1 for c in cases) and len(zero_values) == 1:
        stays.append(f'<li><b>The zeros</b> stay at &minus;Kf/Bf = {fmt(a.zeros[0].real, 6)} 1/s (the last '
                     f'coupling repeated): the force reaches the last cart through N &minus; 1 spring-damper '
                     f'couplings, Gn = F &prod;(Bf s + Kf), so there are N &minus; 1 of them, all minimum phase.</li>')
    kp_min = [c.stable_ranges[0]['min'] for c in cases if c.stable_ranges[0] is not None]
    if kp_min and min(kp_min) > 0:
        stays.append('<li><b>Kp &gt; 0 is needed</b> for every N: the constant term of the characteristic '
                     'polynomial is Kp&middot;Gn(0).</li>')
    changes = [
        f'<li><b>Order and relative degree.</b> G1 has order 2N + 1 ({", ".join(str(c.order) for c in cases)}) '
        f'and relative degree N + 2 ({", ".join(str(c.relative_degree) for c in cases)}): the high-frequency '
        f'phase lag grows by 90&deg; per cart.</li>',
        f'<li><b>Phase lag at low frequency.</b> The phase reaches &minus;180&deg; at '
        f'{", ".join(fmt(c.w180, 3) for c in cases)} rad/s, so the proportional gain the loop tolerates '
        f'{_trend([c.p_gain_limit for c in cases], "falls", "grows")}: '
        f'P-only limit {", ".join(fmt(c.p_gain_limit, 3) for c in cases)} V/m.</li>',
    ]
    modes = [m for c in cases for m in c.spring_modes]
    if modes:
        changes.insert(1, f'<li><b>Extra lightly damped modes.</b> N &minus; 1 spring modes '
                       f'({", ".join(str(len(c.spring_modes)) for c in cases)}), damping ratios '
                       f'{fmt(min(m["damping_ratio"] for m in modes), 2)} &hellip; '
                       f'{fmt(max(m["damping_ratio"] for m in modes), 2)}; the lowest one has '
                       f'{", ".join(fmt(c.spring_modes[0]["frequency"], 3) for c in cases if c.spring_modes)} rad/s. '
                       f'The dominant pole (the slowest envelope) has real part '
                       f'{", ".join(fmt(c.dominant_pole["pole"].real, 3) for c in cases)} 1/s.</li>')
    nested = all(x[2] for x in study.nested_stable)
    changes.append(f'<li><b>The stable region {_trend([c.stable_count for c in cases], "shrinks", "grows")}</b>: '
                   f'{", ".join(str(c.stable_count) for c in cases)} stable '
                   f'points, Kp up to {", ".join(fmt(c.stable_ranges[0]["max"], 4) if c.stable_ranges[0] else "none" for c in cases)} V/m'
                   + ('; on this grid each region lies inside the previous one' if nested and study.nested_stable else '')
                   + f'. The feasible region {_trend([c.feasible_count for c in cases], "shrinks", "grows")}: '
                   f'{", ".join(str(c.feasible_count) for c in cases)} points, '
                   f'Kp up to {", ".join(fmt(c.feasible_ranges[0]["max"], 4) if c.feasible_ranges[0] else "none" for c in cases)} V/m.</li>')
    if len(cases) < 2:
        changes = [f'<li>Only one chain length (N = {ns[0]}) was asked for: nothing to compare.</li>']
    failing = [c for c in cases if c.feasible_count == 0]
    if not failing:
        verdict = (f'<b>A PD on the last cart still meets the spec for every N here</b>: best settling times '
                   f'{", ".join(fmt(c.best[2], 3) for c in cases)} s with overshoot '
                   f'{", ".join(fmt(c.best[3], 3) for c in cases)} %.'
                   + (f' {study.common_feasible_count} grid pairs meet it for all of N = {", ".join(map(str, ns))} '
                      f'at once.' if len(cases) > 1 else ''))
    else:
        parts = []
        for c in failing:
            ts, os_, ratio = (c.approach['min_settling_time'], c.approach['min_overshoot'], c.approach['min_spec_ratio'])
            parts.append(f'N = {c.n_carts}: no grid pair meets the spec; with OS &lt; 10 % the shortest settling '
                         f'time is {fmt(ts["value"], 4) + " s, " + fmt(c.approach["settling_time_miss"], 3) + " s too long" if ts else "never reached"}'
                         f'; with Ts &lt; 5 s the smallest overshoot is '
                         f'{fmt(os_["value"], 4) + " %, " + fmt(c.approach["overshoot_miss"], 3) + " points too high" if os_ else "never reached"}'
                         f'; the best pair misses its worst requirement by a factor {fmt(ratio["value"], 3) if ratio else "&infin;"}')
        verdict = '<b>A PD on the last cart cannot meet the spec for every N</b>: ' + '; '.join(parts) + '.'
    transfer = ''
    if study.reference_gains is not None and len(cases) > 1:
        bad = [x for x in study.reference_results[1:] if not x['feasible']]
        transfer = (f' The gains that are best for N = {ns[0]} do not carry over: on the longer chains they give '
                    + ', '.join(f'N = {x["n_carts"]}: ' + ('unstable' if not x['stable'] else
                                f'Ts {fmt(x["settling_time"], 3)} s, OS {fmt(x["overshoot"], 3)} %')
                                for x in study.reference_results[1:])
                    + '; each chain length needs its own tuning.') if bad else (
            f' The gains that are best for N = {ns[0]} also meet the spec on the longer chains.')
    changes.append(f'<li><b>Can a PD on the last cart meet the spec?</b> {verdict}{transfer}</li>')
    return (f'<p>Chains of N carts: cart 0 on the motor, the PD on the position of the last cart; the extra carts '
            f'repeat the last cart and coupling of the parameters (M = {fmt(last.masses[-1])} kg, Kf = '
            f'{fmt(last.spring_stiffness[-1])} N/m, Bf = {fmt(last.spring_damping[-1])} N&middot;s/m). Gain plane: '
            f'{grid_text}, {esc(study.form)} PD, &tau; = {fmt(study.tau)} s; same requirements as Part 2.</p>'
            '<h3>The open loop</h3>' + table(head, open_rows, 'num')
            + '<h3>The PD loop on the gain plane</h3>' + table(head, closed_rows, 'num')
            + _chain_regions_figure(study) + _chain_pole_zero_figure(study)
            + '<h3>The answer</h3><p><b>What stays the same</b></p><ul>' + ''.join(stays) + '</ul>'
            + '<p><b>What changes</b></p><ul>' + ''.join(changes) + '</ul>')


@section('ladder', 'The ladder of fidelity: from the linear loop to the node graph')
def _ladder_section(ctx: ReportContext) -> str:
    """The same steps through the rungs of `flexcart ladder`; graph rungs as ctx.cache['ladder_graph']."""
    from .ladder import plot_ladder, run_ladder
    kp, kd, how = chosen_gains(ctx)
    graph = ctx.cache.get('ladder_graph', 'none')
    remedy = {'derivative_on': 'measurement', 'rate_limit': 0.2, 'prefilter_tau': None}
    rungs = run_ladder(ctx.params, kp, kd, setpoints=ctx.cache.get('ladder_steps', (0.01, 0.1)), duration=6.0,
                       tau=ctx.tau, pd_form=ctx.form, graph=graph, remedy=remedy)
    head = ['variant', 'step (m)', 'rung', 'RiseTime (s)', 'SettlingTime (s)', 'Overshoot (%)', 'SSE (%)',
            'peak command (V)', 'peak current (A)', 'status']
    rows = []
    for g in rungs:
        r = g.row()
        info = r.get('stepinfo') or {}
        rows.append([esc(g.variant), fmt(g.setpoint), f'{g.number}. {esc(g.name)}', fmt(info.get('RiseTime'), 4),
                     fmt(info.get('SettlingTime'), 4), fmt(info.get('Overshoot'), 4),
                     fmt(100 * r['sse'], 3) if r.get('sse') is not None else 'NaN',
                     fmt(r.get('peak_command'), 4), fmt(r.get('peak_current'), 4),
                     esc(g.status + (f': {g.note}' if g.note else ''))])
    figs = []
    import tempfile
    from pathlib import Path
    for variant in ('as designed', 'remedy'):
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / 'ladder.png'
            plot_ladder(rungs, path, variant)
            if path.is_file():
                data = base64.b64encode(path.read_bytes()).decode('ascii')
                cap = f'ladder overlay, {variant}: passive-cart position, motor voltage, current per rung'
                figs.append(f'<figure><img alt="{esc(cap)}" src="data:image/png;base64,{data}">'
                            f'<figcaption>{esc(cap)}</figcaption></figure>')
    graph_text = {'none': 'Rungs 5-6 (the ROS graph) were not run for this page: `flexcart ladder` runs them.',
                  'lockstep': 'Rung 5 is the ROS node graph in lockstep; rung 6 (realtime) is in `flexcart ladder`.',
                  'all': 'Rungs 5 and 6 are the ROS node graph in lockstep and in realtime.'}[graph]
    return (f'<p>Gains Kp = {fmt(kp)} V/m, Kd = {fmt(kd)} V&middot;s/m ({esc(how)}). Rungs: (1) the continuous '
            'linear loop, (2) the sampled PD with ZOH, (3) + D/A and encoder quantization and the &plusmn;5 V '
            'supply, (4) + end stops and the motor current check, (5) the ROS graph in lockstep, (6) in realtime. '
            f'{esc(graph_text)} With the PD on the error a step of r metres asks for about (Kp + Kd/&tau;) r = '
            f'{fmt((kp + kd / ctx.tau))} r volts at once, so the supply reshapes every large step; the remedy '
            '(derivative on the measurement + a 0.2 m/s reference rate limit) removes the kick.</p>'
            + table(head, rows, 'num') + ''.join(figs))


# The assignment's order: closed-loop TF, stability scan, surfaces, SSE, feasible region,
# chosen gains by simulation, signals.
_ORDER = ['p1-model', 'p1-poles', 'p1-shape', 'p1-stepinfo', 'p1-simulation', 'p1-energy', 'p1-bonus',
          'p2-closed-loop', 'p2-stability', 'p2-surfaces', 'p2-sse', 'p2-feasible', 'p2-simulation', 'p2-signals',
          'ladder', 'q5-chains']
SECTIONS.sort(key=lambda s: _ORDER.index(s.key) if s.key in _ORDER else len(_ORDER))


# ---------------------------------------------------------------------------------------------
# Building the page

CSS = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.45;color:#222}
table{border-collapse:collapse;margin:0.6em 0}td,th{border:1px solid #bbb;padding:3px 8px}
table.num td{font-family:monospace;text-align:right}th{background:#eee}
pre{background:#f6f6f6;padding:0.8em;overflow-x:auto;font-size:85%;white-space:pre-wrap}
figure{margin:1em 0}img{max-width:100%}figcaption{font-size:90%;color:#555}
.missing{background:#fff3e0;border-left:4px solid #e65100;padding:0.5em 1em}h2{border-bottom:1px solid #ccc}"""


def build_html(ctx: ReportContext, sections: list[Section] | None = None) -> str:
    """The whole page. Sections that cannot be produced say why in the page (no numbers)."""
    from flexcart_plant import model
    sections = SECTIONS if sections is None else sections
    body, toc, missing = [], [], []
    for s in sections:
        try:
            content = s.render(ctx)
        except SectionUnavailable as exc:
            content = f'<p class="missing">Not available in this build: {esc(exc)}.</p>'
            missing.append(s.key)
        toc.append(f'<li><a href="#{s.key}">{s.title}</a></li>')
        body.append(f'<section id="{s.key}"><h2>{s.title}</h2>{content}</section>')
    ctx.cache['missing_sections'] = missing
    n = ctx.params.n_carts
    head = (f'<h1>flexcart design report</h1><p>Quanser IP02 + Linear Flexible Joint, {n} cart{"s" if n != 1 else ""}, model: '
            f'{esc(model.SEED_INTERPRETATIONS["physical"][0])}. Controller form: {esc(ctx.form)}, '
            f'&tau; = {fmt(ctx.tau)} s. Requirements on the passive cart&rsquo;s step response: settling time '
            f'&lt; 5 s, overshoot &lt; 10 %, steady-state error &lt; 5 %.</p>')
    return ('<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>flexcart design report</title>'
            f'<style>{CSS}</style></head><body>{head}<nav><ol>{"".join(toc)}</ol></nav>{"".join(body)}</body></html>')


REPORT_NAME = 'flexcart_report.html'


def write_report(out_dir, ctx: ReportContext) -> Path:
    """Write the page to out_dir/flexcart_report.html (out_dir created) and return its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / REPORT_NAME
    path.write_text(build_html(ctx), encoding='utf-8')
    return path
