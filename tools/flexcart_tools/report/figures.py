"""The report's figures (matplotlib, Agg), drawn from numbers and returned as PNG bytes.

The palette is plots.style's (a colour names a model in every figure); the gain-plane regions
keep their colours from map to map. Legends sit outside the axes (below or beside them), every
axis carries its unit. The signal and ladder figures are plots.signals' and plots.ladder's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..plots.style import MODEL, legend_below, png, pyplot

POLE, ZERO = '#1f77b4', '#ff7f0e'
# Gain-plane regions, the same in every map.
REGION = {'unstable': '#d9d9d9', 'stable': '#74c476', 'slow': '#fdae6b', 'overshoot': '#9ecae1',
          'feasible': '#238b45'}
REGION_LABEL = {'unstable': 'unstable', 'stable': 'stable', 'slow': 'stable, settling time >= 5 s',
                'overshoot': 'stable, overshoot >= 10 %', 'feasible': 'feasible (all three requirements)'}


@dataclass
class Figure:
    """A figure of a section: its caption and how to draw it (PNG bytes), drawn when rendered."""
    caption: str
    draw: Callable[[], bytes]
    collapsed: str | None = None        # summary text: the figure sits in a closed <details>


def pole_zero(poles, zeros) -> bytes:
    """Pole-zero map: all of it on a symmetric log axis, and the part near the origin."""
    plt = pyplot()
    poles, zeros = np.asarray(poles, complex), np.asarray(zeros, complex)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, zoom in zip(axes, (False, True)):
        p = poles[np.abs(poles.real) < 200] if zoom else poles
        z = zeros[np.abs(zeros.real) < 200] if zoom else zeros
        hp = ax.scatter(p.real, p.imag, marker='x', s=70, color=POLE, label='poles of G1 (G2: the same without 0)')
        hz = ax.scatter(z.real, z.imag, marker='o', s=70, facecolors='none', edgecolors=ZERO,
                        label='zeros of G1 and G2')
        ax.axvline(0, color='k', lw=0.6)
        ax.axhline(0, color='k', lw=0.6)
        ax.set_xlabel('Re s (1/s)')
        ax.set_ylabel('Im s (rad/s)')
        ax.grid(alpha=0.3)
        top = max(1.0, float(np.max(np.abs(poles.imag))) if poles.size else 1.0)
        ax.set_ylim(-1.3 * top, 1.3 * top)
        ax.set_title('near the origin (|Re s| < 200 1/s)' if zoom else 'all poles and zeros (symmetric log axis)',
                     fontsize=10)
        if not zoom:
            ax.set_xscale('symlog', linthresh=10.0)
    legend_below(fig, [hp, hz], ncol=2)
    fig.tight_layout()
    return png(fig)


def velocity_step(t, analytic, simulated, rig, settling_time: float, final: float, window: float) -> bytes:
    """Q3: analytic vs simulated passive-cart velocity; left the transient, right the full run."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex='col', gridspec_kw={'height_ratios': [3, 1]})
    handles = []
    for col, t_max in enumerate((window, t[-1])):
        ax, ax2 = axes[0, col], axes[1, col]
        h = [ax.plot(t, analytic, lw=2.5, color=MODEL['analytic'], alpha=0.6,
                     label='analytic (partial fractions of G2/s)')[0],
             ax.plot(t, simulated, '--', lw=1.5, color=MODEL['ode'],
                     label='simulated (state space, Radau ODE solver)')[0]]
        if rig is not None:
            tr, vr, applied = rig
            h += ax.plot(tr, vr, ':', lw=1.8, color=MODEL['rig'],
                         label=f'discrete rig, 1 kHz ZOH (D/A gave {applied:.5f} V, scaled to 1 V)')
        ax.axhline(final, color='k', lw=0.5)
        if math.isfinite(settling_time):
            h.append(ax.axvline(settling_time, color='gray', lw=0.8, ls='-.',
                                label=f'settling time {settling_time:.3f} s'))
        ax2.plot(t, np.asarray(simulated) - np.asarray(analytic), color=MODEL['ode'])
        ax.set_xlim(0, t_max)
        ax.set_title(f'first {t_max:.3g} s (the transient)' if col == 0 else f'the whole run ({t_max:g} s)', fontsize=10)
        ax.set_ylabel('passive-cart velocity (m/s)')
        ax2.set_ylabel('simulated - analytic (m/s)')
        ax2.set_xlabel('time (s)')
        for a in (ax, ax2):
            a.grid(alpha=0.3)
        handles = h
    legend_below(fig, handles, ncol=2)
    fig.tight_layout()
    return png(fig)


def _extent(kp, kd):
    dkp, dkd = (kp[1] - kp[0]) / 2, (kd[1] - kd[0]) / 2
    return [kp[0] - dkp, kp[-1] + dkp, kd[0] - dkd, kd[-1] + dkd]


def region_code(stable, feasible, settling_time, overshoot, regions) -> np.ndarray:
    """Index into `regions` per grid point: unstable, stable (or split: too slow / overshoot), feasible."""
    from flexcart_core.spec import SPEC_OVERSHOOT, SPEC_SETTLING_TIME
    code = np.zeros(stable.shape, int)
    if 'stable' in regions:
        code[stable] = regions.index('stable')
    if 'slow' in regions:
        slow = stable & ~feasible & ~(settling_time < SPEC_SETTLING_TIME)
        high = stable & ~feasible & ~slow & ~(overshoot < SPEC_OVERSHOOT)
        code[slow] = regions.index('slow')
        code[high] = regions.index('overshoot')
    if 'feasible' in regions:
        code[feasible] = regions.index('feasible')
    return code


def gain_map(kp, kd, code, regions, title: str, marks=()) -> bytes:
    """A map of the gain plane coloured by region; marks: (kp, kd, style, label)."""
    plt = pyplot()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch
    fig, ax = plt.subplots(figsize=(8, 4.8))
    ax.imshow(code.T, origin='lower', extent=_extent(kp, kd), aspect='auto', interpolation='nearest',
              cmap=ListedColormap([REGION[r] for r in regions]), vmin=0, vmax=len(regions) - 1)
    handles = [Patch(color=REGION[r], label=REGION_LABEL[r]) for r in regions]
    for mkp, mkd, style, label in marks:
        handles += ax.plot(mkp, mkd, style, ms=13, mec='k', mew=0.6, label=label)
    ax.set_xlabel('Kp (V/m)')
    ax.set_ylabel('Kd (V s/m)')
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.2)
    legend_below(fig, handles, ncol=2)
    fig.tight_layout()
    return png(fig)


def surface(kp, kd, values, stable, zlabel: str, title: str, clip: float, spec: float, *, log: bool = False,
            azim: float = -125.0) -> bytes:
    """A 3-D surface over the stable region's bounding box at the scan's full resolution; values
    above `clip` are drawn at `clip` (a flat top) so the useful region stays readable; the red line
    on the floor is where the value crosses the requirement `spec`. log: a logarithmic z axis
    (ticks in the value's unit), so the low valley where the requirement holds is not flattened
    by the walls near the stability boundary."""
    plt = pyplot()
    KP, KD = np.meshgrid(kp, kd, indexing='ij')
    v = np.where(stable, np.minimum(values, clip), np.nan)
    if stable.any():
        i, j = np.nonzero(stable)
        si, sj = slice(max(i.min() - 1, 0), i.max() + 2), slice(max(j.min() - 1, 0), j.max() + 2)
        KP, KD, v = KP[si, sj], KD[si, sj], v[si, sj]
    if log:
        v = np.log10(np.maximum(v, 1e-3 * clip))
        spec = math.log10(spec)
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection='3d')
    finite = np.isfinite(v)
    lo, hi = (float(np.nanmin(v)), float(np.nanmax(v))) if finite.any() else (0.0, 1.0)
    ax.plot_surface(KP, KD, np.ma.masked_invalid(v), rstride=1, cstride=1, cmap='viridis', linewidth=0,
                    antialiased=False, vmin=lo, vmax=hi, rasterized=True)
    if finite.any() and lo < spec < hi:
        ax.contour(KP, KD, np.where(finite, v, hi), levels=[spec], zdir='z', offset=lo, colors='red', linewidths=1.2)
    if log:
        ticks = [x for x in (0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100) if lo - 1e-9 <= math.log10(x) <= hi + 1e-9]
        ax.set_zticks(np.log10(ticks))
        ax.set_zticklabels([f'{x:g}' for x in ticks])
    ax.set_xlabel('Kp (V/m)')
    ax.set_ylabel('Kd (V s/m)')
    ax.set_zlabel(zlabel + (', log axis' if log else ''))
    ax.set_zlim(lo, hi)
    ax.set_title(title, fontsize=10)
    ax.view_init(elev=28 if log else 30, azim=azim)
    return png(fig)


def chain_regions(cases, first_stable, first_kp, first_kd, kp_window) -> bytes:
    """Q5: stable and feasible regions per chain length side by side (cases: (n, ScanResult, best))."""
    plt = pyplot()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch
    regions = ['unstable', 'slow', 'overshoot', 'feasible']
    fig, axes = plt.subplots(1, len(cases), figsize=(4.2 * len(cases), 4.2), sharey=True, squeeze=False)
    for ax, (n, r, best) in zip(axes[0], cases):
        code = region_code(r.stable, r.feasible, r.settling_time, r.overshoot, regions)
        ax.imshow(code.T, origin='lower', aspect='auto', interpolation='nearest', vmin=0, vmax=3,
                  cmap=ListedColormap([REGION[k] for k in regions]), extent=_extent(r.kp_values, r.kd_values))
        if n != cases[0][0] and first_stable.any() and not first_stable.all():
            ax.contour(first_kp, first_kd, first_stable.T.astype(float), levels=[0.5], colors='k',
                       linestyles='--', linewidths=1.0)
        if best is not None:
            ax.plot(best[0], best[1], 'r*', ms=11, mec='k', mew=0.5)
        if kp_window is not None:
            ax.set_xlim(*kp_window)
        ax.set_title(f'N = {n}: {r.stable_count} stable, {r.feasible_count} feasible', fontsize=10)
        ax.set_xlabel('Kp (V/m)')
        ax.grid(alpha=0.2)
    axes[0][0].set_ylabel('Kd (V s/m)')
    handles = [Patch(color=REGION[k], label=REGION_LABEL[k]) for k in regions]
    handles += axes[0][0].plot([], [], 'r*', ms=11, mec='k', mew=0.5, label='best feasible (shortest settling time)')
    handles += axes[0][0].plot([], [], 'k--', label=f'stable boundary for N = {cases[0][0]}')
    legend_below(fig, handles, ncol=3)
    fig.tight_layout()
    return png(fig)


def chain_pole_zero(cases) -> bytes:
    """Q5: open-loop pole-zero maps per chain length (cases: (n, poles, zeros, armature pole))."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(cases), figsize=(4.2 * len(cases), 4.0), sharey=True, squeeze=False)
    for ax, (n, poles, zeros, armature) in zip(axes[0], cases):
        shown = np.array([p for p in poles if p.real > -100])
        hp = ax.scatter(shown.real, shown.imag, marker='x', s=60, color=POLE, label='poles')
        hz = ax.scatter(zeros.real, zeros.imag, marker='o', s=80, facecolors='none', edgecolors=ZERO, label='zeros')
        if zeros.size > 1:
            ax.annotate(f'x{zeros.size}', (zeros[0].real, 0), textcoords='offset points', xytext=(4, 8),
                        fontsize=9, color=ZERO)
        ax.axvline(0, color='k', lw=0.6)
        ax.axhline(0, color='k', lw=0.6)
        ax.set_xlim(-80, 5)
        ax.set_title(f'N = {n} (armature pole {armature.real:.1f} 1/s off scale)', fontsize=9)
        ax.set_xlabel('Re s (1/s)')
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel('Im s (rad/s)')
    legend_below(fig, [hp, hz], ncol=2)
    fig.tight_layout()
    return png(fig)
