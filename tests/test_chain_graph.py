"""The node graph with a chain of three carts: the plant node simulates three carts, the
controller controls the last one, and the lockstep run equals the offline 3-cart rig sample for
sample (the same core, so the same numbers, to the bit)."""
import numpy as np

from flexcart_core.params import load_params
from flexcart_tools.bags import load_run
from flexcart_tools.graph.launcher import run_graph
from flexcart_core.simulate import simulate

# Gains of the 3-cart feasible region (Q5 study: best pair Kp 21, Kd -0.6); a small step.
KP, KD, STEP, DURATION = 21.0, -0.6, 0.01, 2.0


def test_three_cart_graph_controls_the_last_cart_and_equals_the_offline_rig(tmp_path):
    result = run_graph(KP, KD, STEP, DURATION, mode='lockstep', bag=tmp_path / 'three', n_carts=3, progress=False)
    assert result.ok, f'{result.failed}: {result.message}'
    data = load_run(result.bag_path)
    assert data.encoder['counts'].shape == (int(DURATION * 1000) + 1, 3)
    assert data.state['position'].shape[1] == 3
    sim = simulate(load_params(n_carts=3), KP, KD, setpoint=STEP, duration=DURATION, fidelity='rig')
    assert np.array_equal(data.encoder['counts'], sim.counts)
    assert np.array_equal(data.state['position'], sim.position)
    # The controlled cart is the last: it is the one that reaches the setpoint region.
    assert abs(data.state['position'][-1, 2] - STEP) < 0.2 * STEP
