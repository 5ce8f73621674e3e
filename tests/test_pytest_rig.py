"""The pytest rig for users' controllers: the `flexcart_rig` fixture (plugin of flexcart-tools).

The fixture is used here exactly as a user's test uses it: through the installed `pytest11`
entry point, nothing imported from the plugin. Expected values are independent of the rig:
an offline loop written here around the project's Rig class (what the plant node wraps), the
project's offline `simulate(..., fidelity='rig')` for the PD node, hand-set sample numbers for
the silent controllers.
"""
import time

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from flexcart_msgs.msg import EncoderCounts, MotorCommand

from flexcart_controller.pd_node import PDControllerNode
from flexcart_core.params import load_params
from flexcart_core.rig import Rig
from flexcart_tools.graph.rig_run import RigError
from flexcart_core.simulate import simulate

QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
RES = 2.275e-5        # m/count, the rig's encoder


class MyPController(Node):
    """A user-style controller: P on the passive cart, saturated at +-5 V, 500 Hz (every 2nd
    sample of the 1 kHz plant), answering each controller-tick sample with its number."""

    def __init__(self, context, kp, setpoint, answer_until=None):
        super().__init__('my_p_controller', context=context)
        self.kp, self.setpoint, self.answer_until = kp, setpoint, answer_until
        self.pub = self.create_publisher(MotorCommand, 'motor_command', QOS)
        self.create_subscription(EncoderCounts, 'encoder', self.on_encoder, QOS)

    def on_encoder(self, msg):
        if msg.sample % 2:
            return
        if self.answer_until is not None and msg.sample > self.answer_until:
            return                                   # goes silent
        y = msg.counts[-1] * RES
        cmd = MotorCommand()
        cmd.sample = msg.sample
        cmd.voltage = min(5.0, max(-5.0, self.kp * (self.setpoint - y)))
        self.pub.publish(cmd)


def offline_p_loop(kp, setpoint, seconds, initial_position):
    """The same P law around the project's Rig, lockstep as the plant node runs it."""
    rig = Rig(load_params(), dt=0.001, initial_position=initial_position)
    n = int(round(seconds * 1000))
    x = [rig.state_vector()[:2].copy()]
    counts = [rig.encoder_counts().copy()]
    commands = []
    u = 0.0
    for k in range(n):
        if k % 2 == 0:
            u = min(5.0, max(-5.0, kp * (setpoint - counts[-1][-1] * RES)))
            commands.append(u)
        rig.step(u)
        x.append(rig.state_vector()[:2].copy())
        counts.append(rig.encoder_counts().copy())
    return np.array(x), np.array(counts), np.array(commands)


def test_user_p_controller_through_the_rig_equals_an_offline_loop_and_meets_the_spec(flexcart_rig):
    kp, step, x0 = 20.0, 0.01, 0.05
    node = MyPController(flexcart_rig.context, kp, step)
    flexcart_rig.add_node(node)
    run = flexcart_rig.run(3.0, initial_position=x0)

    x, counts, commands = offline_p_loop(kp, step, 3.0, x0)
    assert run.t.shape == (3001,) and run.t[-1] == pytest.approx(3.0)
    assert run.positions.shape == (3001, 2) and run.counts.shape == (3001, 2)
    assert np.array_equal(run.positions, x)
    assert np.array_equal(run.counts, counts)
    assert np.array_equal(run.commands, commands)
    assert run.commands.shape == (1500,)
    assert run.positions[0].tolist() == [x0, x0]                 # the plant parameter reached the plant
    # What the plant put on the motor: the 12-bit D/A of the command (20 V / 4096 per code), with
    # 0 V before the first step.
    assert run.voltage[0] == 0.0
    lsb = 20.0 / 4096
    assert np.allclose(run.voltage[1::2], np.round(commands / lsb) * lsb, atol=1e-12, rtol=0)
    assert np.all(np.abs(run.current) < 1.0)
    # A type-1 loop: the passive cart ends at the step (within a few counts of D/A dead band).
    assert abs(run.final_value() - step) < 5e-4
    info = run.stepinfo()
    assert set(info) == {'RiseTime', 'SettlingTime', 'SettlingMin', 'SettlingMax', 'Overshoot',
                         'Undershoot', 'Peak', 'PeakTime'}
    assert 0.0 < info['RiseTime'] < info['SettlingTime'] < 3.0
    assert run.meets_spec(step) and all(run.spec_checks(step).values())
    assert not run.meets_spec(2 * step)                         # 50 % steady-state error


def test_pd_node_through_the_rig_equals_flexcart_simulate_rig_sample_for_sample(flexcart_rig):
    kp, kd, step = 20.0, 1.0, 0.01
    node = PDControllerNode(context=flexcart_rig.context, parameter_overrides=[
        _param('kp', kp), _param('kd', kd), _param('setpoint', step)])
    flexcart_rig.add_node(node)
    run = flexcart_rig.run(2.0)
    sim = simulate(load_params(), kp, kd, setpoint=step, duration=2.0, fidelity='rig')
    assert np.array_equal(run.counts, sim.counts)
    assert np.array_equal(run.positions, sim.position)
    assert np.array_equal(run.current, sim.current)
    assert np.array_equal(run.voltage, sim.voltage)
    assert np.array_equal(run.commands, sim.command[run.tick_samples])
    assert np.array_equal(run.tick_samples, np.arange(0, 2000, 2))


def test_silent_user_controller_fails_fast_naming_the_sample_it_waited_for(flexcart_rig):
    node = MyPController(flexcart_rig.context, 20.0, 0.01, answer_until=10)   # answers 0..10, then not
    flexcart_rig.add_node(node)
    t0 = time.monotonic()
    with pytest.raises(RigError, match=r'did not answer sample 12 \(t = 0\.0120 s\) within 0\.5 s') as err:
        flexcart_rig.run(1.0, answer_timeout=0.5)
    assert 'last answered: 10' in str(err.value)
    # The rig's watchdog, not the plant's own 60 s start-up / 5 s lockstep timeout, ended it.
    assert time.monotonic() - t0 < 20.0


def test_controller_that_never_answers_fails_on_sample_0(flexcart_rig):
    node = MyPController(flexcart_rig.context, 20.0, 0.01, answer_until=-1)
    flexcart_rig.add_node(node)
    with pytest.raises(RigError, match=r'did not answer sample 0 .*last answered: none'):
        flexcart_rig.run(1.0, answer_timeout=0.5)


def test_rig_refuses_unknown_plant_parameter_and_a_second_commanding_node(flexcart_rig):
    flexcart_rig.add_node(MyPController(flexcart_rig.context, 20.0, 0.01))
    with pytest.raises(RigError, match='plant: parameter no_such_thing: no such parameter$'):
        flexcart_rig.run(0.1, no_such_thing=1.0)
    with pytest.raises(RigError, match=r'plant: parameter drop_probabilty: .*did you mean drop_probability\?'):
        flexcart_rig.run(0.1, drop_probabilty=0.1)
    with pytest.raises(RigError, match='set by the rig'):
        flexcart_rig.run(0.1, mode='realtime')
    with pytest.raises(RigError, match='plant: parameter masses'):
        flexcart_rig.run(0.1, masses=[0.96, -1.0])
    second = Node('second_writer', context=flexcart_rig.context)
    second.create_publisher(MotorCommand, 'motor_command', QOS)
    flexcart_rig.add_node(second)
    with pytest.raises(RigError, match='2 publishers of motor_command'):
        flexcart_rig.run(0.1)


def test_rig_refuses_a_node_of_another_context(flexcart_rig):
    import rclpy
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=flexcart_rig.domain_id)
    try:
        node = Node('elsewhere', context=ctx)
        with pytest.raises(RigError, match='context=flexcart_rig.context'):
            flexcart_rig.add_node(node)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_two_runs_in_one_test_each_start_from_the_initial_state(flexcart_rig):
    flexcart_rig.add_node(MyPController(flexcart_rig.context, 20.0, 0.01))
    a = flexcart_rig.run(0.5)
    b = flexcart_rig.run(0.5)
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.commands, b.commands)


def _param(name, value):
    from rclpy.parameter import Parameter
    return Parameter(name, value=value)


class Raising(MyPController):
    def on_encoder(self, msg):
        if msg.sample == 6:
            raise ZeroDivisionError('my bug at sample 6')
        super().on_encoder(msg)


def test_exception_in_the_users_callback_fails_the_run_with_it(flexcart_rig):
    flexcart_rig.add_node(Raising(flexcart_rig.context, 20.0, 0.01))
    with pytest.raises(RigError, match='callback raised.*ZeroDivisionError: my bug at sample 6'):
        flexcart_rig.run(0.5)


def test_library_use_without_the_fixture_single_threaded_executor_gives_the_same_run():
    from flexcart_tools.graph.rig_harness import FlexcartRig
    runs = []
    for executor in ('single', 'events'):
        rig = FlexcartRig(executor=executor)
        try:
            rig.add_node(MyPController(rig.context, 20.0, 0.01))
            runs.append(rig.run(0.3))
        finally:
            rig.close()
    a, b = runs
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.commands, b.commands)


def test_the_readme_example_passes_as_printed_from_a_directory_of_its_own(tmp_path):
    """The README's complete example test, copied out of the README as a user would, run by a
    pytest of its own in a folder outside the project (no conftest, no pytest.ini): the fixture
    comes from the installed plugin's entry point alone."""
    import re
    import subprocess
    import sys
    from pathlib import Path
    readme = (Path(__file__).resolve().parents[1] / 'README.md').read_text()
    section = readme.split('## Testing your own controller with pytest', 1)[1].split('\n## ', 1)[0]
    blocks = re.findall(r'```python\n(.*?)```', section, re.S)
    assert len(blocks) == 1, 'the section shows one complete test'
    (tmp_path / 'test_my_controller.py').write_text(blocks[0])
    out = subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider', 'test_my_controller.py'],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert re.search(r'\b1 passed\b', out.stdout), out.stdout[-2000:]


# ----------------------------------------------------------------------- misuse a user can make

class Misbehaving(MyPController):
    """Answers like MyPController except at one sample: with `value` (NaN, 50 V), after sleeping
    `sleep` s in its callback, or not at all (`silent_from`: that sample and every later one)."""

    def __init__(self, context, at=10, value=None, sleep=0.0, silent_from=None):
        super().__init__(context, 20.0, 0.01)
        self.at, self.value, self.sleep, self.silent_from = at, value, sleep, silent_from

    def on_encoder(self, msg):
        if self.silent_from is not None and msg.sample >= self.silent_from:
            return
        if msg.sample == self.at and self.sleep:
            time.sleep(self.sleep)
        if msg.sample == self.at and self.value is not None:
            self.pub.publish(MotorCommand(voltage=self.value, sample=msg.sample))
            return
        super().on_encoder(msg)


@pytest.mark.parametrize('seconds', [0.0004, 1e-9])
def test_a_run_shorter_than_one_plant_period_is_refused_not_a_hang(flexcart_rig, seconds):
    # round(seconds * rate) = 0 samples meant "run forever" to the plant.
    flexcart_rig.add_node(MyPController(flexcart_rig.context, 20.0, 0.01))
    with pytest.raises(RigError, match=r'plant: parameter duration: must be 0 \(run forever\) or at least one plant period \(0\.001 s\)'):
        flexcart_rig.run(seconds)


@pytest.mark.parametrize('value, reason', [(float('nan'), 'non-finite voltage'), (50.0, 'beyond the D/A range')])
def test_an_answer_the_plant_refuses_fails_the_run_at_once_with_the_plant_s_reason(flexcart_rig, value, reason):
    # The plant refused it and waited its 60 s lockstep timeout; the run then passed, with the
    # refused value in run.commands.
    flexcart_rig.add_node(Misbehaving(flexcart_rig.context, at=10, value=value))
    t0 = time.monotonic()
    with pytest.raises(RigError, match=f'the plant refused the answer to sample 10: .*{reason}'):
        flexcart_rig.run(0.2, answer_timeout=1.0)
    assert time.monotonic() - t0 < 30.0


def test_a_controller_silent_at_the_last_sample_fails_naming_it(flexcart_rig):
    # The plant waits for the answer to a last sample on a controller tick (200 of a 0.2 s run);
    # the watchdog did not, so the run took the plant's 60 s and passed.
    flexcart_rig.add_node(Misbehaving(flexcart_rig.context, silent_from=200))
    t0 = time.monotonic()
    with pytest.raises(RigError, match=r'did not answer sample 200 .*last answered: 198'):
        flexcart_rig.run(0.2, answer_timeout=0.5)
    assert time.monotonic() - t0 < 30.0


def test_a_callback_that_blocks_longer_than_the_answer_timeout_fails_the_run_naming_the_sample(flexcart_rig):
    # The watchdog was fed by a timer of the same executor: while the callback slept, nothing
    # reached it, and a 3 s late answer passed.
    flexcart_rig.add_node(Misbehaving(flexcart_rig.context, at=10, sleep=1.5))
    with pytest.raises(RigError, match=r'did not answer sample 10 .*within 0\.5 s'):
        flexcart_rig.run(0.2, answer_timeout=0.5)


def test_encoder_samples_the_plant_drops_on_purpose_are_not_a_lost_run(flexcart_rig):
    """drop_probability: the plant leaves samples between ticks out (a tick sample is sent with
    the counts the controller holds). The run failed: 'lost 7 encoder samples on the wire'."""
    flexcart_rig.add_node(MyPController(flexcart_rig.context, 20.0, 0.01))
    run = flexcart_rig.run(0.2, drop_probability=0.1, rng_seed=1)
    clean = flexcart_rig.run(0.2)
    missing = ~run.encoder_received
    assert 0 < missing.sum() < 60 and not missing[run.tick_samples].any()
    k = np.flatnonzero(missing)
    assert np.array_equal(run.counts[k], run.counts[k - 1])        # held, as the controller holds them
    assert clean.encoder_received.all() and run.commands.size == clean.commands.size == 100


@pytest.mark.parametrize('params, match', [({'use_sim_time': True}, 'use_sim_time'),
                                           ({'n_carts': 2.5}, 'n_carts'), ({'encoder_bits': 24.7}, 'encoder_bits')])
def test_plant_parameters_the_rig_cannot_honour_are_refused_in_one_line(flexcart_rig, params, match):
    # use_sim_time failed after 5 s with "the plant did not start"; n_carts 2.5 ran 2 carts.
    flexcart_rig.add_node(MyPController(flexcart_rig.context, 20.0, 0.01))
    with pytest.raises(RigError, match=match):
        flexcart_rig.run(0.1, **params)


def test_a_run_after_a_failed_run_runs(flexcart_rig):
    # It failed with "2 publishers of encoder before the run": the failed run's plant was not
    # counted among the earlier runs' plants.
    node = Misbehaving(flexcart_rig.context, silent_from=10)
    flexcart_rig.add_node(node)
    with pytest.raises(RigError, match='did not answer sample 10'):
        flexcart_rig.run(0.2, answer_timeout=0.3)
    node.silent_from = None
    run = flexcart_rig.run(0.2)
    assert run.commands.size == 100


def test_commanded_is_the_command_applied_over_the_step_into_each_sample_as_voltage_is(flexcart_rig):
    # The docstring said "in force from sample k on" (SimResult.command's meaning); the arrays
    # are, like voltage, of the step that led to sample k (0 at k = 0).
    flexcart_rig.add_node(MyPController(flexcart_rig.context, 20.0, 0.01))
    run = flexcart_rig.run(0.1)
    assert run.commanded[0] == 0.0
    assert np.array_equal(run.commanded[1:], np.repeat(run.commands, 2))
    from flexcart_tools.graph.rig_run import RigRun
    assert 'in force from sample k on' not in RigRun.__doc__


@pytest.mark.parametrize('bad', ['abc', [0.01], float('nan'), 0.0])
def test_stepinfo_refuses_a_setpoint_that_is_no_displacement_as_sse_does(flexcart_rig, bad):
    # stepinfo('abc') raised Python's own "could not convert string to float"; [0.01] a TypeError.
    flexcart_rig.add_node(MyPController(flexcart_rig.context, 20.0, 0.01))
    run = flexcart_rig.run(0.05)
    for call in (run.stepinfo, run.sse, run.meets_spec):
        with pytest.raises(ValueError, match='setpoint must be a'):
            call(bad)


def test_a_users_node_that_also_publishes_encoder_is_named(flexcart_rig):
    # "another graph or plant on ROS domain N?" named nobody.
    node = MyPController(flexcart_rig.context, 20.0, 0.01)
    node.create_publisher(EncoderCounts, 'encoder', QOS)
    flexcart_rig.add_node(node)
    with pytest.raises(RigError, match=r'publishers of encoder .*also: /my_p_controller\)'):
        flexcart_rig.run(0.05)
