"""The 4-panel signal figure of one run: cart positions (+ target), motor voltage (+ the
controller's demand and the supply limit), motor current (+ the recommended maximum), power.

One drawing (`draw_panels`) for every run: a simulation (SimResult: `from_result`) or a recorded
bag (bags.RunData: `from_run`, displacements from the start, encoder and linear prediction
overlaid). `write_figure` writes the one-column PNG of `flexcart simulate`, `analyze` and the
demo; `transient_and_run_png` is the report's two-column figure (the transient, the whole run).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .style import LIMIT, OTHER_CART, UNCLAMPED, legend_below, png, pyplot, save

COLOR = '#1f77b4'


@dataclass
class Curve:
    t: np.ndarray
    y: np.ndarray
    label: str
    style: dict = field(default_factory=dict)


@dataclass
class Signals:
    """One run's signals (SI units). position: (T, n carts), the last cart the controlled one."""
    t: np.ndarray
    position: np.ndarray
    voltage: np.ndarray
    current: np.ndarray
    power: np.ndarray
    target: float
    voltage_limit: float
    max_current: float
    stepped: bool = False                 # the voltage is held between samples (ZOH)
    demand: Curve | None = None           # what the controller asked for, beside the motor voltage
    overlays: list[Curve] = field(default_factory=list)    # more curves on the position panel
    cart_note: str = ''                   # appended to the cart labels, e.g. ' (truth)'
    position_label: str = 'position (m)'


def from_result(result) -> Signals:
    """A SimResult (flexcart_core.simulate): the rig's PD output before the clamp as the demand."""
    demand = None
    if result.unsaturated_command is not None:
        demand = Curve(result.t, result.unsaturated_command, 'PD output before the clamp',
                       dict(drawstyle='steps-post'))
    return Signals(result.t, result.position, result.voltage, result.current, result.power, result.target,
                   result.voltage_limit, result.max_current, stepped=result.fidelity == 'rig', demand=demand)


def from_run(data, setpoint: float, params, prediction=None) -> Signals:
    """A recorded run (bags.RunData): displacements from the start, the passive cart's encoder,
    the commanded voltage and (if given) the linear prediction (SimResult)."""
    st, enc = data.state, data.encoder
    res = data.meta_float('encoder_resolution', params.encoder_resolution)
    overlays = [Curve(enc['t'], enc['counts'][:, -1] * res, 'passive cart (encoder)',
                      dict(lw=0.8, drawstyle='steps-post'))]
    if prediction is not None:
        overlays += [Curve(prediction.t, prediction.position[:, -1] - prediction.position[0, -1],
                           'passive cart, linear prediction', dict(color='k', ls='--', lw=0.9)),
                     Curve(prediction.t, prediction.position[:, 0] - prediction.position[0, 0],
                           'active cart, linear prediction', dict(color='0.4', ls=':', lw=0.9))]
    demand = None
    if data.command is not None:
        mine = data.command['applied']
        demand = Curve(data.command['t'][mine], data.command['voltage'][mine], 'commanded', dict(lw=0.6))
    return Signals(st['t'], st['position'] - st['position'][0], st['voltage'], st['current'], st['power'],
                   setpoint, params.voltage_limit, params.max_current, demand=demand, overlays=overlays,
                   cart_note=' (truth)', position_label='displacement (m)')


def draw_panels(axes, s: Signals, color: str = COLOR) -> list:
    """The four panels into axes[0..3]; returns the legend handles."""
    n = s.position.shape[1]
    handles = []
    for i in range(n):
        passive = i == n - 1
        label = ('passive cart' + (s.cart_note or ' (controlled)') if passive else
                 ('active cart' if i == 0 else f'cart {i}') + s.cart_note)
        handles += axes[0].plot(s.t, s.position[:, i], color=color if passive else OTHER_CART,
                                lw=1.6 if passive else 1.0, ls='-' if passive or i == 0 else '--', label=label)
    for c in s.overlays:
        handles += axes[0].plot(c.t, c.y, label=c.label, **c.style)
    handles.append(axes[0].axhline(s.target, color='k', ls=':', lw=0.8, label='target'))
    if s.demand is not None:
        handles += axes[1].plot(s.demand.t, s.demand.y, **dict(dict(color=UNCLAMPED, lw=0.8), **s.demand.style),
                                label=s.demand.label)
    handles += axes[1].plot(s.t, s.voltage, color=color, label='motor voltage',
                            **(dict(drawstyle='steps-pre') if s.stepped else {}))
    for sign in (1, -1):      # one legend entry for the pair of limits
        lim_v = axes[1].axhline(sign * s.voltage_limit, color=LIMIT, ls='--', lw=0.8,
                                label=f'supply limit +-{s.voltage_limit:g} V' if sign > 0 else '_nolegend_')
        lim_i = axes[2].axhline(sign * s.max_current, color=LIMIT, ls='-.', lw=0.8,
                                label=f'recommended current +-{s.max_current:g} A' if sign > 0 else '_nolegend_')
        if sign > 0:
            handles += [lim_v, lim_i]
    # Show the controller's demand beyond the supply, but keep the +-limit band readable.
    peak = max(float(np.max(np.abs(s.voltage))),
               float(np.max(np.abs(s.demand.y))) if s.demand is not None and s.demand.y.size else 0.0)
    lim = min(max(1.2 * s.voltage_limit, 1.1 * peak), 4 * s.voltage_limit)
    axes[1].set_ylim(-lim, lim)
    axes[2].plot(s.t, s.current, color=color)
    axes[3].plot(s.t, s.power, color=color)
    for ax, label in zip(axes, (s.position_label, 'voltage (V)', 'current (A)', 'power (W)')):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[3].set_xlabel('time (s)')
    return handles


def write_figure(s: Signals, path, title: str, color: str = COLOR) -> None:
    """The four panels in one column, legends inside, to a PNG file."""
    fig, axes = pyplot().subplots(4, 1, figsize=(9, 10), sharex=True)
    draw_panels(axes, s, color)
    for ax in axes[:3]:
        ax.legend(loc='best', fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    save(fig, path)


def write_result_figure(result, path, title: str | None = None) -> None:
    """`flexcart simulate`'s figure of a SimResult."""
    st = result.settings
    write_figure(from_result(result), path,
                 title or f"{result.fidelity} fidelity: Kp={st['kp']:g}, Kd={st['kd']:g}, step {result.setpoint:g} m")


def write_run_figure(data, setpoint: float, params, prediction, out_dir) -> list:
    """`flexcart analyze`'s figure of a recorded run: out_dir/<bag>_run.png."""
    out_dir.mkdir(parents=True, exist_ok=True)
    name = Path(data.path).resolve().name          # `analyze .`: the folder's own name
    path = out_dir / f'{name}_run.png'
    write_figure(from_run(data, setpoint, params, prediction), path, f'recorded run {name}')
    return [path]


def transient_and_run_png(result, title: str, color: str) -> bytes:
    """The report's figure of a SimResult: left the transient (about three settling times),
    right the whole run; one legend below."""
    fig, axes = pyplot().subplots(4, 2, figsize=(12, 10), sharex='col')
    ts = result.stepinfo()['SettlingTime']
    window = float(min(result.t[-1], max(1.0, 3.0 * ts))) if math.isfinite(ts) else float(result.t[-1])
    signals = from_result(result)
    for col in (0, 1):
        handles = draw_panels(axes[:, col], signals, color)
        axes[0, col].set_xlim(0, window if col == 0 else float(result.t[-1]))
        axes[0, col].set_title(f'first {window:.3g} s (the transient)' if col == 0 else
                               f'the whole run ({result.t[-1]:g} s)', fontsize=10)
    fig.suptitle(title)
    legend_below(fig, handles, ncol=3)
    fig.tight_layout()
    return png(fig)
