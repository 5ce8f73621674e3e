"""The 4-panel signal figure of a closed-loop run: cart positions, voltage, current, power (PNG)."""
from __future__ import annotations

from flexcart_core.simulate import SimResult


def plot_result(result: SimResult, path, title: str | None = None, overlays=()) -> None:
    """Four panels: cart positions (+ target), voltage, current (+- max_current), power. PNG."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    t = result.t
    n = result.position.shape[1]
    for i in range(n):
        label = 'active cart 0' if i == 0 else ('passive cart (controlled)' if i == n - 1 else f'cart {i}')
        axes[0].plot(t, result.position[:, i], label=label)
    axes[0].axhline(result.target, color='k', ls=':', lw=0.8, label='target')
    axes[0].set_ylabel('position (m)')
    axes[0].legend(loc='best', fontsize=8)
    style = dict(drawstyle='steps-pre') if result.fidelity == 'rig' else {}
    if result.fidelity == 'rig':
        axes[1].plot(t, result.unsaturated_command, color='0.6', lw=0.8, drawstyle='steps-post',
                     label='PD output (before D/A, unsaturated)')
    axes[1].plot(t, result.voltage, label='motor voltage', **style)
    axes[1].axhline(result.voltage_limit, color='r', ls='--', lw=0.8)
    axes[1].axhline(-result.voltage_limit, color='r', ls='--', lw=0.8)
    # Show the PD's demand beyond the supply, but keep the +-limit band readable.
    lim = min(max(1.2 * result.voltage_limit, 1.1 * result.peak_command), 4 * result.voltage_limit)
    axes[1].set_ylim(-lim, lim)
    axes[1].set_ylabel('voltage (V)')
    axes[1].legend(loc='best', fontsize=8)
    axes[2].plot(t, result.current)
    axes[2].axhline(result.max_current, color='r', ls='--', lw=0.8, label='recommended max')
    axes[2].axhline(-result.max_current, color='r', ls='--', lw=0.8)
    axes[2].set_ylabel('current (A)')
    axes[2].legend(loc='best', fontsize=8)
    axes[3].plot(t, result.power)
    axes[3].set_ylabel('power (W)')
    axes[3].set_xlabel('time (s)')
    for ax in axes:
        ax.grid(True, alpha=0.3)
    s = result.settings
    fig.suptitle(title or f"{result.fidelity} fidelity: Kp={s['kp']:g}, Kd={s['kd']:g}, step {result.setpoint:g} m")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
