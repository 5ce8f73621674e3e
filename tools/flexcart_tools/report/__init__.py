"""The design report: one self-contained HTML page answering Part 1, Part 2 and the reflection Q5
(longer chains) of the assignment from the current parameters (figures embedded as base64 PNG,
formulas as MathML; no script, no external file or URL).

The report is data, then HTML: each section of `SECTIONS` computes a dict of numbers and figures
from a `ReportContext` (part1.py, part2.py, chains.py; `section_data`), and one renderer
(`build_html`, with the templates of render_part1/render_part2/render_q5) writes the page. A
section that cannot be produced for these inputs (`SectionSkipped`) says why, without numbers.
"""
from __future__ import annotations

from pathlib import Path

from . import chains, part1, part2, render_part1, render_part2, render_q5
from .context import ASSIGNMENT_KD, ASSIGNMENT_KP, PLANTS, ReportContext, Section, SectionSkipped
from .html import esc, fmt

__all__ = ['ASSIGNMENT_KD', 'ASSIGNMENT_KP', 'PLANTS', 'REPORT_NAME', 'ReportContext', 'SECTIONS', 'Section',
           'SectionSkipped', 'build_html', 'report_data', 'section_data', 'write_report']

# The assignment's order: open loop (model, poles, shape, stepinfo, simulation, energy, bonus),
# closed-loop TF, stability scan, surfaces, SSE, feasible region, chosen gains by simulation,
# signals, the ladder, Q5.
SECTIONS: list[Section] = [
    Section('p1-model', 'Part 1 &mdash; the open-loop transfer functions G1 and G2', part1.model_data),
    Section('p1-poles', 'Q1 &mdash; poles and zeros of G1 and G2', part1.poles_data),
    Section('p1-shape', 'Q1 &mdash; how the poles shape the velocity step response', part1.shape_data),
    Section('p1-stepinfo', 'Q2 &mdash; stepinfo of the velocity step response, and the pole that sets the settling '
                           'time', part1.stepinfo_data),
    Section('p1-simulation', 'Q3 &mdash; velocity step response: simulated vs analytic', part1.simulation_data),
    Section('p1-energy', 'Q4 &mdash; do the poles dissipate energy?', part1.energy_data),
    Section('p1-bonus', 'Bonus &mdash; G1 and G2 derived symbolically, and the comparison with the seed',
            part1.bonus_data),
    Section('p2-closed-loop', 'Part 2 &mdash; the closed-loop transfer function with the PD', part2.closed_loop_data),
    Section('p2-stability', 'Part 2 &mdash; stability over the gain plane', part2.stability_data),
    Section('p2-surfaces', 'Part 2 &mdash; settling time and overshoot over the stable region (3-D)',
            part2.surfaces_data),
    Section('p2-sse', 'Part 2 &mdash; steady-state error by the final value theorem', part2.sse_data),
    Section('p2-feasible', 'Part 2 &mdash; the feasible region (all three requirements)', part2.feasible_data),
    Section('p2-simulation', 'Part 2 &mdash; the chosen gains meet the requirements (simulation)',
            part2.simulation_data),
    Section('p2-signals', 'Part 2 &mdash; control voltage, motor current and motor power', part2.signals_data),
    Section('ladder', 'The ladder of fidelity: from the linear loop to the node graph', chains.ladder_data),
    Section('q5-chains', 'Q5 &mdash; longer chains: actuate the first cart, control the last', chains.chains_data),
]

TEMPLATES = {
    'p1-model': render_part1.model, 'p1-poles': render_part1.poles, 'p1-shape': render_part1.shape,
    'p1-stepinfo': render_part1.stepinfo, 'p1-simulation': render_part1.simulation,
    'p1-energy': render_part1.energy, 'p1-bonus': render_part1.bonus,
    'p2-closed-loop': render_part2.closed_loop, 'p2-stability': render_part2.stability,
    'p2-surfaces': render_part2.surfaces, 'p2-sse': render_part2.sse, 'p2-feasible': render_part2.feasible,
    'p2-simulation': render_part2.simulation, 'p2-signals': render_part2.signals,
    'ladder': render_q5.ladder, 'q5-chains': render_q5.chains,
}

REPORT_NAME = 'flexcart_report.html'

CSS = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.45;color:#222;padding:0 1em}
table{border-collapse:collapse;margin:0.6em 0}td,th{border:1px solid #bbb;padding:3px 8px}
table.num td{font-family:monospace;text-align:right}th{background:#eee}
table.formula td:nth-child(2){text-align:left;font-family:inherit}table.coef{font-size:90%}
.tf{display:flex;flex-wrap:wrap;gap:1.5em;align-items:center}.tf>div{flex:1 1 420px}.unit{color:#555;font-size:90%}
math[display=block]{margin:0.5em 0;font-size:115%}.wide{overflow-x:auto;max-width:100%}
figure{margin:1em 0}img{max-width:100%}figcaption{font-size:90%;color:#555}
.ok{color:#1b5e20}.fail{color:#b71c1c}
.missing{background:#fff3e0;border-left:4px solid #e65100;padding:0.5em 1em}h2{border-bottom:1px solid #ccc}"""


def section_data(ctx: ReportContext, section: Section) -> dict:
    """The section's numbers and figures, or {'skipped': reason} when it cannot be produced."""
    try:
        return section.data(ctx)
    except SectionSkipped as exc:
        return {'skipped': str(exc)}


def report_data(ctx: ReportContext, sections: list[Section] | None = None) -> dict:
    """{section key: data dict} of the whole page (figures not drawn)."""
    return {s.key: section_data(ctx, s) for s in (SECTIONS if sections is None else sections)}


def _header(ctx: ReportContext) -> str:
    from flexcart_core import model
    n = ctx.params.n_carts
    plant = ('G1 derived from the parameters, ' + esc(model.SEED_INTERPRETATIONS['physical'][0]) if ctx.plant == 'derived'
             else 'the seed&rsquo;s printed G1 for the transfer-function sections (the time simulations integrate '
                  'the physical model of the parameters)')
    return (f'<h1>flexcart design report</h1><p>Quanser IP02 + Linear Flexible Joint, {n} cart{"s" if n != 1 else ""}, '
            f'plant: {plant}. Controller form: {esc(ctx.form)}, &tau; = {fmt(ctx.tau)} s. Requirements on the passive '
            'cart&rsquo;s step response: settling time &lt; 5 s, overshoot &lt; 10 %, steady-state error &lt; 5 %.</p>')


def build_html(ctx: ReportContext, sections: list[Section] | None = None) -> str:
    """The whole page. Sections that cannot be produced say why in the page (no numbers)."""
    sections = SECTIONS if sections is None else sections
    body, toc, skipped = [], [], []
    for s in sections:
        data = section_data(ctx, s)
        if 'skipped' in data:
            content = f'<p class="missing">Not produced for these inputs: {esc(data["skipped"])}.</p>'
            skipped.append(s.key)
        else:
            content = TEMPLATES[s.key](data)
        toc.append(f'<li><a href="#{s.key}">{s.title}</a></li>')
        body.append(f'<section id="{s.key}"><h2>{s.title}</h2>{content}</section>')
    ctx.cache['missing_sections'] = skipped
    return ('<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>flexcart design report</title>'
            f'<style>{CSS}</style></head><body>{_header(ctx)}<nav><ol>{"".join(toc)}</ol></nav>{"".join(body)}'
            '</body></html>')


def write_report(out_dir, ctx: ReportContext) -> Path:
    """Write the page to out_dir/flexcart_report.html (out_dir created) and return its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / REPORT_NAME
    path.write_text(build_html(ctx), encoding='utf-8')
    return path
