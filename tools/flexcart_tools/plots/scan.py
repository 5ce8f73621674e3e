"""The scan's figures: the stability and feasible-region maps and the 3-D surfaces of a ScanResult (PNG)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from flexcart_core.scan import ScanResult

from .style import pyplot, save


def scan_figures(result: ScanResult, out: Path) -> dict:
    """The PNG figures of a scan in the folder out: {name: path}."""
    plt = pyplot()
    KP, KD = np.meshgrid(result.kp_values, result.kd_values, indexing='ij')
    extent = [result.kp_values[0], result.kp_values[-1], result.kd_values[0], result.kd_values[-1]]
    files = {}

    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.imshow(result.stable.T.astype(float), origin='lower', extent=extent, aspect='auto',
              cmap='RdYlGn', vmin=0, vmax=1, interpolation='nearest')
    ax.set_xlabel('Kp (V/m)')
    ax.set_ylabel('Kd (V s/m)')
    ax.set_title(f'Closed-loop stability (green: stable, {result.stable_count} of {result.stable.size} points)')
    fig.tight_layout()
    files['stability'] = str(out / 'stability_map.png')
    save(fig, files['stability'])

    # The 3-D surfaces show the stable region's bounding box (the rest is NaN).
    if result.stable.any():
        si, sj = np.nonzero(result.stable)
        box = (slice(max(si.min() - 1, 0), si.max() + 2), slice(max(sj.min() - 1, 0), sj.max() + 2))
    else:
        box = (slice(None), slice(None))

    def surface(values, name, zlabel, title, clip=None):
        v = np.where(result.stable, values, np.nan)
        if clip is not None:
            v = np.where(v > clip, np.nan, v)
        v, kpb, kdb = v[box], KP[box], KD[box]
        fig = plt.figure(figsize=(7.5, 5.5))
        ax = fig.add_subplot(projection='3d')
        step_kp = max(1, v.shape[0] // 120)
        step_kd = max(1, v.shape[1] // 120)
        ax.plot_surface(kpb[::step_kp, ::step_kd], kdb[::step_kp, ::step_kd], v[::step_kp, ::step_kd],
                        cmap='viridis', linewidth=0, antialiased=False)
        ax.set_xlabel('Kp (V/m)')
        ax.set_ylabel('Kd (V s/m)')
        ax.set_zlabel(zlabel)
        ax.set_title(title)
        fig.tight_layout()
        path = str(out / f'{name}.png')
        save(fig, path)
        return path

    files['settling_surface'] = surface(result.settling_time, 'settling_time_surface', 'settling time (s)',
                                        'Settling time (2 %) over the stable region (clipped at 20 s)', clip=20.0)
    files['overshoot_surface'] = surface(result.overshoot, 'overshoot_surface', 'overshoot (%)',
                                         'Overshoot over the stable region (clipped at 100 %)', clip=100.0)
    files['damping_surface'] = surface(result.damping_ratio, 'damping_ratio_surface', 'damping ratio',
                                       'Damping ratio of the dominant poles')

    fig, ax = plt.subplots(figsize=(7, 4.5))
    code = np.where(result.feasible, 2, np.where(result.stable, 1, 0)).T
    from matplotlib.colors import ListedColormap
    ax.imshow(code, origin='lower', extent=extent, aspect='auto', interpolation='nearest',
              cmap=ListedColormap(['#dddddd', '#9ecae1', '#238b45']), vmin=0, vmax=2)
    best = result.best_feasible()
    if best:
        ax.plot(best[0], best[1], 'r*', ms=12, label=f'best: Kp={best[0]:g}, Kd={best[1]:g}, Ts={best[2]:.3f} s')
        ax.legend(loc='upper left', fontsize=8)
    ax.set_xlabel('Kp (V/m)')
    ax.set_ylabel('Kd (V s/m)')
    ax.set_title(f'Feasible region (green, {result.feasible_count} points): Ts < 5 s, OS < 10 %, |SSE| < 5 %\n'
                 'blue: stable but failing a requirement, grey: unstable', fontsize=9)
    fig.tight_layout()
    files['feasible'] = str(out / 'feasible_region.png')
    save(fig, files['feasible'])
    return files
