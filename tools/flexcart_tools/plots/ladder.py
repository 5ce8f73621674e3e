"""The ladder of fidelity's overlay: the rungs of one variant (flexcart_core.ladder) on one
figure, passive-cart position, motor voltage and current, one column per step."""
from __future__ import annotations

import numpy as np

from .style import LIMIT, MODEL, RUNG_MODEL, legend_below, png, pyplot, save


def ladder_figure(runs: list[tuple[int, str, float, object]], variant: str, full: bool):
    """Overlay of the rungs of one variant (runs: (number, name, step, SimResult)): passive-cart
    position, motor voltage, current; one column per step. full=False: the transient (position
    over 1.5 s, voltage and current over 0.3 s, where saturation acts); True: the whole run."""
    plt = pyplot()
    steps = sorted({r[2] for r in runs}, key=abs)
    fig, axes = plt.subplots(3, len(steps), figsize=(6.0 * len(steps), 8.5), squeeze=False)
    widths = {1: 2.4, 2: 1.5, 3: 1.3, 4: 1.0, 5: 1.0, 6: 1.0}
    dashes = {1: '-', 2: '-', 3: '-', 4: '--', 5: ':', 6: '-.'}
    handles = {}
    for j, step in enumerate(steps):
        chosen = [r for r in runs if r[2] == step]
        for number, name, _, res in chosen:
            style = dict(color=MODEL[RUNG_MODEL[number]], lw=widths[number], ls=dashes[number],
                         alpha=0.55 if number == 1 else 1.0)
            handles[number] = axes[0, j].plot(res.t, res.position[:, -1], label=f'{number}. {name}', **style)[0]
            axes[1, j].plot(res.t, res.voltage, **style)
            axes[2, j].plot(res.t, res.current, **style)
        res = chosen[0][3]
        for sign in (1, -1):
            axes[1, j].axhline(sign * res.voltage_limit, color=LIMIT, lw=0.7, ls='--')
            axes[2, j].axhline(sign * res.max_current, color=LIMIT, lw=0.7, ls='-.')
        vmax = max(float(np.max(np.abs(r[3].voltage))) for r in chosen)
        top = min(1.1 * vmax, 6 * res.voltage_limit) + 0.2
        axes[1, j].set_ylim(-top, top)
        t_end = float(res.t[-1])
        for i, (label, window) in enumerate((('passive-cart position (m)', 1.5), ('motor voltage (V)', 0.3),
                                             ('motor current (A)', 0.3))):
            axes[i, j].set_xlim(0, t_end if full else min(t_end, window))
            axes[i, j].set_ylabel(label)
            axes[i, j].set_xlabel('time (s)')
            axes[i, j].grid(alpha=0.3)
        axes[0, j].set_title(f'step {step:g} m ({variant})' + ('' if full else ': the transient'), fontsize=10)
    legend_below(fig, [handles[k] for k in sorted(handles)], ncol=3)
    fig.tight_layout()
    return fig


def ladder_png(runs, variant: str, full: bool) -> bytes:
    return png(ladder_figure(runs, variant, full))


def write_ladder_figure(rungs, path, variant: str) -> None:
    """`flexcart ladder`'s figure of the rungs (ladder.Rung) of one variant: the transient."""
    runs = [(g.number, g.name, g.setpoint, g.result) for g in rungs if g.variant == variant and g.result is not None]
    if runs:
        save(ladder_figure(runs, variant, full=False), path, tight=True)
