"""The robust design's figure: the nominal feasible region beside the share of Monte Carlo samples
meeting the spec (PNG)."""
from __future__ import annotations

import numpy as np

from flexcart_core.robust import DesignResult

from .style import pyplot, save


def design_figure(result: DesignResult, path) -> str:
    """Nominal feasible region beside the share of samples meeting the spec (robust region outlined)."""
    from matplotlib.colors import ListedColormap
    plt = pyplot()

    extent = [result.kp_values[0], result.kp_values[-1], result.kd_values[0], result.kd_values[-1]]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=True)
    axes[0].imshow(result.nominal_feasible.T.astype(float), origin='lower', extent=extent, aspect='auto',
                   cmap=ListedColormap(['#dddddd', '#238b45']), vmin=0, vmax=1, interpolation='nearest')
    axes[0].set_title(f'Nominal feasible region ({int(result.nominal_feasible.sum())} points)')
    img = axes[1].imshow(np.ma.masked_invalid(result.share).T, origin='lower', extent=extent, aspect='auto',
                         cmap='viridis', vmin=0, vmax=1, interpolation='nearest')
    robust = np.nan_to_num(result.share, nan=0.0) >= 1.0
    if robust.any() and (~robust).any():
        axes[1].contour(result.kp_values, result.kd_values, robust.T.astype(float), levels=[0.5], colors='r',
                        linewidths=1.2)
    axes[1].set_title(f'Share of {result.samples} samples meeting the spec\n(red: all samples, '
                      f'{int(robust.sum())} points)', fontsize=10)
    fig.colorbar(img, ax=axes[1], label='share of samples')
    for ax in axes:
        ax.set_xlabel('Kp (V/m)')
        if result.kp is not None:
            ax.plot(result.kp, result.kd, 'r*', ms=12)
    axes[0].set_ylabel('Kd (V s/m)')
    if result.kp is not None:
        fig.suptitle(f'Robust design: Kp = {result.kp:g}, Kd = {result.kd:g} '
                     f'({100 * result.best_share:.1f} % of samples meet Ts < 5 s, OS < 10 %, |SSE| < 5 %)')
    fig.tight_layout()
    save(fig, path)
    return str(path)
