"""Noisy encoders (issue 5): with 2 counts of Gaussian noise on every encoder reading the graph
keeps running, meets the spec, and is still the offline noisy rig sample for sample (the same
seeded noise draws in the same core)."""
import numpy as np

from flexcart_core.params import load_params
from flexcart_tools.bags import load_run
from flexcart_tools.analysis import analyze_run
from flexcart_tools.graph.launcher import run_graph
from flexcart_core.simulate import simulate

KP, KD, STEP, DURATION, NOISE, SEED = 20.0, 1.0, 0.01, 6.0, 2.0, 11


def test_noisy_encoders_keep_the_loop_running_and_meet_the_spec(tmp_path):
    result = run_graph(KP, KD, STEP, DURATION, mode='lockstep', bag=tmp_path / 'noisy', progress=False,
                       plant_args={'encoder_noise': NOISE, 'rng_seed': SEED})
    assert result.ok, f'{result.failed}: {result.message}'
    data = load_run(result.bag_path)
    sim = simulate(load_params(), KP, KD, setpoint=STEP, duration=DURATION, fidelity='rig',
                   encoder_noise=NOISE, rng_seed=SEED)
    assert np.array_equal(data.encoder['counts'], sim.counts)
    # The noise is really there: readings of the resting passive cart at the end scatter by
    # about NOISE counts (std of 1000 samples, between half and twice the requested spread).
    tail = data.encoder['counts'][-1000:, -1]
    assert 0.5 * NOISE < np.std(tail) < 2.0 * NOISE
    summary = analyze_run(data, STEP)
    assert summary['ground_truth']['meets_spec'] == {'settling': True, 'overshoot': True, 'sse': True}
    assert summary['timed_out_samples'] == 0
