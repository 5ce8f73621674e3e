"""What every figure of flexcart shares: matplotlib on Agg, one palette, PNG output.

A colour names a model (the analytic / linear loop is black, the rig simulation orange, ...) in
every figure; the gain-plane regions keep their colours from map to map.
"""
from __future__ import annotations

import io

# A colour per model (fidelity), the same in every figure.
MODEL = {'analytic': 'black', 'linear': 'black', 'ode': '#17becf', 'sampled': '#1f77b4', 'rig': '#ff7f0e',
         'end stops': '#2ca02c', 'lockstep': '#d62728', 'realtime': '#9467bd', 'graph': '#d62728'}
RUNG_MODEL = {1: 'linear', 2: 'sampled', 3: 'rig', 4: 'end stops', 5: 'lockstep', 6: 'realtime'}
OTHER_CART = '#8c8c8c'        # the carts that are not controlled
LIMIT = '#8b0000'             # supply and current limits (dashed)
UNCLAMPED = '#bbbbbb'         # the PD output before the clamp


def pyplot():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def png(fig) -> bytes:
    """The figure as PNG bytes (closed)."""
    buf = io.BytesIO()
    fig.savefig(buf, format='png', dpi=100, bbox_inches='tight')
    pyplot().close(fig)
    return buf.getvalue()


def save(fig, path, dpi: int = 110, tight: bool = False) -> None:
    """The figure written to path (closed); `tight`: cropped to what is drawn (a legend below
    the axes included)."""
    fig.savefig(path, dpi=dpi, **({'bbox_inches': 'tight'} if tight else {}))
    pyplot().close(fig)


def legend_below(fig, handles, ncol: int = 3) -> None:
    """One legend for the figure, under the axes (never over the data)."""
    fig.legend(handles=handles, loc='upper center', ncol=ncol, fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 0.0))
