"""Issue 5 fault "encoder samples delayed": the plant parameter encoder_delay_samples = d makes the
EncoderCounts message of sample k carry the counts of sample k - d; the controller keeps running.

Expectation, independent of the nodes: the offline lockstep loop of the shared contract
(`if k % D == 0: u = pd.update(r, counts[k - d][-1] * res); rig.step(u)`) with the measurement
delayed by the same d samples. Lockstep is deterministic, so the graph must equal it sample for
sample. How far the figures move: Kp = 20 V/m, Kd = 1 V*s/m is a slow, well-damped loop
(control.margin of C(s) G1(s) with the derived G1: crossover 2.46 rad/s, phase margin 81 deg), so
a 5 ms delay costs 2.46 * 0.005 rad = 0.7 deg of phase margin: the step response must stay within
the spec and move little (bounds below; measured: Ts 1.266 -> 1.247 s, OS 0.007 -> 0.008 %).
"""
import numpy as np

from flexcart_core.pd import DiscretePD
from flexcart_core.params import load_params
from flexcart_core.rig import Rig
from flexcart_tools.bags import load_run
from flexcart_tools.graph.launcher import run_graph
from flexcart_core.stepinfo import sampled_stepinfo

KP, KD, STEP, DURATION = 20.0, 1.0, 0.01, 6.0
DELAY = 5          # plant samples = 5 ms at 1 kHz
D = 2              # 1 kHz plant / 500 Hz controller


def offline_delayed_loop(delay: int):
    """(true counts (T, N), position (T, N), command per controller tick) of the offline loop."""
    params = load_params()
    rig = Rig(params, dt=1e-3)
    pd = DiscretePD(KP, KD, tau=0.005, dt=D * 1e-3, voltage_limit=params.voltage_limit)
    steps = int(round(DURATION * 1000))
    counts, position, commands = [], [], {}
    u = 0.0
    for k in range(steps + 1):
        counts.append(rig.encoder_counts().copy())
        position.append(rig.state().position.copy())
        if k % D == 0:
            measured = counts[max(0, k - delay)]
            u = pd.update(STEP, measured[-1] * params.encoder_resolution)
            commands[k] = u
        if k == steps:
            break
        rig.step(u)
    return np.array(counts), np.array(position), commands


def test_encoder_delayed_5_samples_loop_equals_offline_delayed_loop_and_meets_the_spec(tmp_path):
    result = run_graph(KP, KD, STEP, DURATION, mode='lockstep', bag=tmp_path / 'delay',
                       plant_args={'encoder_delay_samples': DELAY}, progress=False)
    assert result.ok, f'{result.failed}: {result.message}'
    data = load_run(result.bag_path)
    assert data.complete and data.problems == []
    true_counts, position, commands = offline_delayed_loop(DELAY)
    n = true_counts.shape[0]
    assert np.array_equal(data.encoder['sample'], np.arange(n))
    # The message of sample k carries the counts of sample k - 5 (the start-up counts before that).
    delayed = true_counts[np.maximum(np.arange(n) - DELAY, 0)]
    assert np.array_equal(data.encoder['counts'], delayed)
    assert not np.array_equal(delayed, true_counts)            # the step moves the carts within 5 ms
    assert np.array_equal(data.state['position'], position)    # ground truth is not delayed
    assert np.array_equal(data.command['voltage'], [commands[k] for k in data.command['sample'].tolist()])

    # Figures: delayed graph run vs the same loop without delay (offline), ground-truth position.
    t = data.state['t']
    with_delay = sampled_stepinfo(t, position[:, -1] - position[0, -1], y_initial=0.0)
    _, pos0, _ = offline_delayed_loop(0)
    no_delay = sampled_stepinfo(t, pos0[:, -1] - pos0[0, -1], y_initial=0.0)
    print(f'\n  stepinfo without delay: Ts {no_delay["SettlingTime"]:.4f} s, OS {no_delay["Overshoot"]:.3f} %, '
          f'Tr {no_delay["RiseTime"]:.4f} s')
    print(f'  stepinfo with {DELAY} ms delay: Ts {with_delay["SettlingTime"]:.4f} s, '
          f'OS {with_delay["Overshoot"]:.3f} %, Tr {with_delay["RiseTime"]:.4f} s')
    sse = (STEP - (position[-1, -1] - position[0, -1])) / STEP
    # Spec: Ts < 5 s, OS < 10 %, |sse| < 5 %.
    assert with_delay['SettlingTime'] < 5.0 and with_delay['Overshoot'] < 10.0 and abs(sse) < 0.05
    # 0.7 deg less of an 81 deg phase margin: settling within 10 %, overshoot within
    # 2 percentage points of the undelayed loop (a delay that destabilised or was ignored fails
    # the equality above; these bound how much 5 ms may cost).
    assert abs(with_delay['SettlingTime'] - no_delay['SettlingTime']) < 0.1 * no_delay['SettlingTime']
    assert abs(with_delay['Overshoot'] - no_delay['Overshoot']) < 2.0
    assert np.max(np.abs(data.command['voltage'])) <= 5.0
