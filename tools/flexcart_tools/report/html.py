"""HTML building blocks of the renderer: escaping, number formatting, tables, embedded figures."""
from __future__ import annotations

import base64
import html
import math

import numpy as np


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
    head = ''.join(f'<th>{h}</th>' for h in header)   # headers are literal HTML of the renderer
    body = ''.join('<tr>' + ''.join(f'<td>{c}</td>' for c in r) + '</tr>' for r in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def figure(fig) -> str:
    """A figures.Figure drawn and embedded as a base64 PNG (in a closed <details> if collapsed)."""
    data = base64.b64encode(fig.draw()).decode('ascii')
    out = (f'<figure><img alt="{esc(fig.caption)}" src="data:image/png;base64,{data}">'
           f'<figcaption>{esc(fig.caption)}</figcaption></figure>')
    if fig.collapsed:
        out = f'<details><summary>{esc(fig.collapsed)}</summary>{out}</details>'
    return out


def figures(data: dict) -> str:
    return ''.join(figure(f) for f in data.get('figures', ()))


def range_text(rng, unit: str, digits: int = 5) -> str:
    return '&mdash;' if rng is None else f'{fmt(rng["min"], digits)} &hellip; {fmt(rng["max"], digits)} {unit}'


def region_text(kp_range, kd_range) -> str:
    if kp_range is None:
        return 'none'
    return (f'Kp from {fmt(kp_range["min"])} to {fmt(kp_range["max"])} V/m, Kd from '
            f'{fmt(kd_range["min"])} to {fmt(kd_range["max"])} V&middot;s/m')


def grid_text(g: dict) -> str:
    return (f'Kp &isin; [{fmt(g["kp"]["min"])}, {fmt(g["kp"]["max"])}] V/m &times; Kd &isin; '
            f'[{fmt(g["kd"]["min"])}, {fmt(g["kd"]["max"])}] V&middot;s/m, {g["kp"]["n"]} &times; '
            f'{g["kd"]["n"]} = <span class="count" data-key="grid-points">{g["points"]}</span> points '
            f'(steps {fmt(g["kp_step"], 4)} V/m, {fmt(g["kd_step"], 4)} V&middot;s/m)')


def count(key: str, value) -> str:
    """A number the page shares with `flexcart scan --json`, tagged so that a browser test can read it."""
    return f'<span class="count" data-key="{key}">{value}</span>'


def controller_text(form: str, tau: float) -> str:
    if form == 'filtered-derivative':
        return f'C(s) = Kp + Kd s/(&tau; s + 1), &tau; = {fmt(tau)} s'
    return f'C(s) = (Kp + Kd s)/(&tau; s + 1), &tau; = {fmt(tau)} s'
