"""Node-level tests: the real plant and controller nodes spun in an executor inside the test.

Each test has its own rclpy Context, a SingleThreadedExecutor spinning in a thread (joined before
shutdown) and a probe node that plays the other side (controller or plant). Expected values are
hand-derived: D/A codes of the Q4 (20 V / 4096 = 4.8828125 mV per code), P-only law values,
the rig's 2.275e-5 m/count.
"""
import math
import os
import subprocess
import threading
import time
from pathlib import Path

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

from flexcart_msgs.msg import EncoderCounts, MotorCommand, PlantState

from flexcart_controller.pd_node import PDControllerNode
from flexcart_plant.plant_node import PlantNode

ROOT = Path(__file__).resolve().parents[1]
RES = 2.275e-5          # m/count
LSB = 20.0 / 4096       # V per D/A code
QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def P(name, value):
    return Parameter(name, value=value)


class Harness:
    def __init__(self):
        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.nodes = []
        self.thread = None
        self.probe = self.add(Node('probe', context=self.ctx))
        self.received = {}

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def listen(self, msg_type, topic):
        bucket = self.received.setdefault(topic, [])
        self.probe.create_subscription(msg_type, topic, bucket.append, QOS)
        return bucket

    def publisher(self, msg_type, topic):
        return self.probe.create_publisher(msg_type, topic, QOS)

    def start(self):
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def wait_for(self, predicate, timeout=10.0):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if predicate():
                return True
            time.sleep(0.005)
        return predicate()

    def close(self):
        self.executor.shutdown()
        if self.thread is not None:
            self.thread.join(timeout=5)
        for n in self.nodes:
            n.destroy_node()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def encoder_msg(sample, counts):
    m = EncoderCounts()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)   # judged by age
    m.sample = sample
    m.counts = list(counts)
    return m


def command_msg(voltage, sample=0):
    m = MotorCommand()
    # Stamped now: the plant judges a command's age by its stamp (and refuses unstamped ones
    # in realtime as from before the run).
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
    m.voltage = float(voltage)
    m.sample = sample
    return m


def started_controller(h, mode_overrides, params):
    """A PD node under test, its encoder publisher and motor_command matched both ways."""
    overrides = mode_overrides + [P(k, v) for k, v in params.items()]
    node = h.add(PDControllerNode(context=h.ctx, parameter_overrides=overrides))
    commands = h.listen(MotorCommand, 'motor_command')
    pub = h.publisher(EncoderCounts, 'encoder')
    h.start()
    assert h.wait_for(lambda: pub.get_subscription_count() >= 1 and node.pub.get_subscription_count() >= 1)
    return node, pub, commands


def lockstep_controller(h, **params):
    return started_controller(h, [P('mode', 'lockstep'), P('kd', 0.0)], params)


def realtime_controller(h, **params):
    return started_controller(h, [P('mode', 'realtime'), P('rate', 200.0)], params)


# ----------------------------------------------------------------------------- controller

def test_controller_answers_tick_sample_with_p_law_and_ignores_off_tick_samples(h):
    node, pub, commands = lockstep_controller(h, kp=20.0, setpoint=0.01)
    pub.publish(encoder_msg(1, [0, 0]))                # k % 2 != 0: not a controller tick
    pub.publish(encoder_msg(0, [0, 100]))
    assert h.wait_for(lambda: len(commands) >= 1)
    time.sleep(0.1)
    assert len(commands) == 1
    assert commands[0].sample == 0
    # P only: 20 V/m * (0.01 m - 100 counts * 2.275e-5 m/count) = 0.1545 V
    assert commands[0].voltage == pytest.approx(20.0 * (0.01 - 100 * RES), rel=1e-12)


def test_controller_holds_commands_until_its_readers_match_and_not_when_one_goes_later(h):
    """wait_subscribers = 2 (plant + recorder): the answer to sample 0 waits until motor_command
    has its second reader, then goes out; a reader lost later (a recorder that died) must not hold
    the plant's commands: the answers to samples 2 and 4 still go out, to the one left. Before,
    the controller held every command while it had fewer readers, the run stalled at 0 V."""
    node = h.add(PDControllerNode(context=h.ctx, parameter_overrides=[
        P('mode', 'lockstep'), P('kp', 20.0), P('kd', 0.0), P('setpoint', 0.01), P('wait_subscribers', 2)]))
    commands = h.listen(MotorCommand, 'motor_command')
    pub = h.publisher(EncoderCounts, 'encoder')
    h.start()
    assert h.wait_for(lambda: pub.get_subscription_count() >= 1 and node.pub.get_subscription_count() == 1)
    pub.publish(encoder_msg(0, [0, 0]))
    time.sleep(0.2)                                   # the 5 ms flush timer looked many times
    assert commands == []
    second = Node('second_reader', context=h.ctx)
    second.create_subscription(MotorCommand, 'motor_command', lambda m: None, QOS)
    assert h.wait_for(lambda: [c.sample for c in commands] == [0])
    second.destroy_node()
    assert h.wait_for(lambda: node.pub.get_subscription_count() == 1)
    pub.publish(encoder_msg(2, [0, 10]))
    pub.publish(encoder_msg(4, [0, 20]))
    assert h.wait_for(lambda: [c.sample for c in commands] == [0, 2, 4])
    assert commands[2].voltage == pytest.approx(20.0 * (0.01 - 20 * RES), rel=1e-12)


def test_controller_realtime_sends_nothing_until_its_readers_match_so_the_last_reader_gets_the_kick(h):
    """Realtime, wait_subscribers = 2 (plant + recorder). A reader matches a writer only once the
    writer has matched it too, and the two sides of a match are discovered separately: on a loaded
    machine the recorder had matched motor_command (the launcher's start gate) while the
    controller's writer had not yet matched the recorder, and the bag lost the first commands with
    the step's derivative kick (a CI run: first recorded non-zero command 0.59 V, not 3.80 V).
    So no command (and no PD update) until motor_command has both readers; the first then is the
    kick, from rest: Kp e + Kd (1 - exp(-dt/tau)) / dt e, dt = 1/200 s, tau = 0.005 s (default)."""
    node, pub, commands = realtime_controller(h, kp=50.0, kd=2.0, setpoint=0.01, wait_subscribers=2)
    assert node.pub.get_subscription_count() == 1
    k = 0

    def feed_until(predicate, timeout=10.0):
        nonlocal k
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end and not predicate():
            pub.publish(encoder_msg(k, [0, 0]))
            k += 1
            time.sleep(0.005)
        return predicate()

    feed_until(lambda: False, timeout=0.2)             # ~40 ticks with fresh samples, one reader
    assert commands == []
    late = []
    second = h.add(Node('second_reader', context=h.ctx))
    second.create_subscription(MotorCommand, 'motor_command', late.append, QOS)
    assert feed_until(lambda: len(late) >= 1 and len(commands) >= 1)
    kick = 50.0 * 0.01 + 2.0 * (1.0 - math.exp(-1.0)) / 0.005 * 0.01     # 3.0284 V
    assert late[0].voltage == pytest.approx(kick, rel=1e-9)
    assert commands[0].voltage == pytest.approx(kick, rel=1e-9)


def test_controller_answers_duplicate_sample_with_the_same_voltage_without_a_second_update(h):
    node, pub, commands = lockstep_controller(h, kp=20.0, kd=1.0, setpoint=0.01)
    pub.publish(encoder_msg(0, [0, 0]))
    assert h.wait_for(lambda: len(commands) >= 1)
    pub.publish(encoder_msg(0, [0, 0]))
    assert h.wait_for(lambda: len(commands) >= 2)
    assert commands[1].voltage == commands[0].voltage and commands[1].sample == 0
    # The filter state advanced once: the next tick with the same counts carries the decayed
    # derivative kick, exp(-0.002/0.005) of the first one (kp part unchanged).
    pub.publish(encoder_msg(2, [0, 0]))
    assert h.wait_for(lambda: len(commands) >= 3)
    kick0 = commands[0].voltage - 20.0 * 0.01
    kick1 = commands[2].voltage - 20.0 * 0.01
    assert kick1 == pytest.approx(kick0 * math.exp(-0.4), rel=1e-9)


@pytest.mark.parametrize('setpoint,expected', [(0.1, 5.0), (-0.1, -5.0)])
def test_controller_saturates_at_plus_minus_5_volts(h, setpoint, expected):
    node, pub, commands = lockstep_controller(h, kp=200.0, setpoint=setpoint)
    pub.publish(encoder_msg(0, [0, 0]))                # asks 200 * 0.1 = 20 V
    assert h.wait_for(lambda: len(commands) >= 1)
    assert commands[0].voltage == expected


def test_controller_rejects_encoder_counts_with_wrong_number_of_carts(h):
    node, pub, commands = lockstep_controller(h, kp=20.0, setpoint=0.01)
    pub.publish(encoder_msg(0, [0, 0, 0]))
    assert h.wait_for(lambda: node.rejected == 1)
    time.sleep(0.1)
    assert commands == []


def test_controller_parameter_changes_accepted_and_refused_keep_old_value(h):
    node, pub, commands = lockstep_controller(h, kp=20.0, setpoint=0.01)
    ok = node.set_parameters([P('setpoint', 0.02)])[0]
    assert ok.successful
    for bad in (P('setpoint', float('nan')), P('setpoint', 2.0), P('kp', 5000.0), P('kd', float('inf'))):
        result = node.set_parameters([bad])[0]
        assert not result.successful and result.reason
    assert not node.set_parameters([P('kp', 'fast')])[0].successful   # wrong type
    assert not node.set_parameters([P('tau', 0.01)])[0].successful   # fixed at start-up
    assert node.get_parameter('setpoint').value == 0.02
    assert node.get_parameter('kp').value == 20.0
    assert node.get_parameter('tau').value == 0.005
    # The accepted setpoint is the one the law uses: 20 * (0.02 - 0) = 0.4 V.
    pub.publish(encoder_msg(0, [0, 0]))
    assert h.wait_for(lambda: len(commands) >= 1)
    assert commands[0].voltage == pytest.approx(0.4, rel=1e-12)


def test_controller_commands_zero_volts_after_encoder_timeout(h):
    node, pub, commands = realtime_controller(h, kp=20.0, kd=0.0, setpoint=0.01, encoder_timeout=0.05)
    t_end = time.monotonic() + 0.3
    k = 0
    while time.monotonic() < t_end:
        pub.publish(encoder_msg(k, [0, 0]))
        k += 1
        time.sleep(0.005)
    n_fed = len(commands)
    assert any(c.voltage == pytest.approx(0.2) for c in commands[:n_fed])   # 20 * 0.01
    # Commands from 15 ticks (> 0.05 s at 200 Hz) after the last sample on: waited for, not
    # timed (at load ~15 the executor thread of this process got < 25 ticks in 0.3 s).
    assert h.wait_for(lambda: len(commands) > n_fed + 25, timeout=30)
    late = commands[n_fed + 15:]
    assert all(c.voltage == 0.0 for c in late)
    assert node.encoder_lost


# ----------------------------------------------------------------------------- plant

def realtime_plant(h, **params):
    overrides = [P('mode', 'realtime'), P('rate', 200.0)] + [P(k, v) for k, v in params.items()]
    node = h.add(PlantNode(context=h.ctx, parameter_overrides=overrides))
    states = h.listen(PlantState, 'plant_state')
    h.listen(EncoderCounts, 'encoder')
    pub = h.publisher(MotorCommand, 'motor_command')
    h.start()
    assert h.wait_for(lambda: pub.get_subscription_count() >= 1 and len(states) > 0)
    return node, pub, states


def feed(pub, voltage, seconds, period=0.005):
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        pub.publish(command_msg(voltage))
        time.sleep(period)


def _stamp(msg):
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def test_plant_applies_dac_quantization_and_saturates_at_5_volts(h):
    # Waited for in the states published from each feed on, not read from the last one at its end:
    # at load ~19 the probe's states lagged the feed (the last was still the previous command).
    node, pub, states = realtime_plant(h, command_timeout=0.2)

    def applied(voltage, seconds, expect):
        n0 = len(states)
        feed(pub, voltage, seconds)
        return h.wait_for(lambda: any(expect(s) for s in states[n0:]), timeout=30)
    # 3.0 V / 4.8828125 mV = 614.4 -> code 614 -> 2.998046875 V
    assert 614 * LSB == 2.998046875
    assert applied(3.0, 0.2, lambda s: s.voltage == 2.998046875)
    # 9 V is within the D/A range (+-10 V; beyond it a command is refused): saturated at 5 V.
    assert applied(9.0, 0.2, lambda s: s.voltage == 5.0 and s.commanded_voltage == 9.0)
    assert applied(-7.0, 0.2, lambda s: s.voltage == -5.0)


def test_plant_drives_zero_volts_when_commands_stop_for_command_timeout(h):
    node, pub, states = realtime_plant(h, command_timeout=0.05)
    n0 = len(states)
    feed(pub, 3.0, 0.3)
    t_last = time.time()             # system clock, like the plant's stamps
    assert h.wait_for(lambda: any(s.voltage == 2.998046875 and not s.command_timed_out for s in states[n0:]))
    # States stamped from 0.1 s after the last command on (> command_timeout + one period),
    # waited for by their stamps, not counted from the probe's arrivals (which lag under load).
    def late():
        return [s for s in states if _stamp(s) > t_last + 0.1]
    assert h.wait_for(lambda: len(late()) > 10, timeout=30)
    assert all(s.voltage == 0.0 and s.command_timed_out for s in late())


def test_plant_rejects_nan_and_inf_commands_without_integrating_them(h):
    node, pub, states = realtime_plant(h, command_timeout=0.5)
    feed(pub, 2.0, 0.1)
    for bad in (float('nan'), float('inf'), float('-inf')):
        pub.publish(command_msg(bad))
    assert h.wait_for(lambda: states and states[-1].rejected_commands == 3)
    time.sleep(0.05)
    assert all(math.isfinite(s.voltage) and math.isfinite(s.current) for s in states)
    assert all(math.isfinite(x) for s in states for x in s.position)
    # The last valid command (2.0 V -> code 410 -> 2.001953125 V) stays in force.
    assert states[-1].voltage == 410 * LSB


def test_plant_encoder_counts_are_integers_quantized_at_2_275e_5_m(h):
    node = h.add(PlantNode(context=h.ctx, parameter_overrides=[P('mode', 'lockstep'), P('duration', 0.4),
                                                               P('initial_position', 0.1)]))
    states = h.listen(PlantState, 'plant_state')
    encoders = h.listen(EncoderCounts, 'encoder')
    pub = h.publisher(MotorCommand, 'motor_command')

    def answer(msg):   # a constant 2 V controller
        if msg.sample % 2 == 0:
            pub.publish(command_msg(2.0, msg.sample))
    h.probe.create_subscription(EncoderCounts, 'encoder', answer, QOS)
    h.start()
    assert h.wait_for(lambda: node.finished.done(), timeout=30)
    assert h.wait_for(lambda: len(states) >= 401 and len(encoders) >= 401)
    truth = {s.sample: s.position for s in states}
    x0 = truth[0]
    moved = 0
    for e in encoders:
        assert all(isinstance(c, int) for c in e.counts)
        for cart, c in enumerate(e.counts):
            displacement = truth[e.sample][cart] - x0[cart]
            assert abs(c * RES - displacement) <= RES / 2 + 1e-12
        moved = max(moved, abs(e.counts[-1]))
    assert moved > 100      # the carts moved over many counts
    # Quantization is visible: the encoder reading differs from the truth by a fraction of a count.
    errors = {round((truth[e.sample][-1] - x0[-1]) - e.counts[-1] * RES, 9) for e in encoders[50:]}
    assert len(errors) > 10


def test_plant_lockstep_applies_each_command_for_two_steps_and_waits_for_it(h):
    node = h.add(PlantNode(context=h.ctx, parameter_overrides=[P('mode', 'lockstep'), P('duration', 0.01)]))
    states = h.listen(PlantState, 'plant_state')
    encoders = h.listen(EncoderCounts, 'encoder')
    pub = h.publisher(MotorCommand, 'motor_command')
    h.start()
    assert h.wait_for(lambda: len(encoders) == 1)
    time.sleep(0.05)
    assert len(states) == 1 and node.rig.sample == 0        # waits for the answer to sample 0
    pub.publish(command_msg(1.0, 0))
    assert h.wait_for(lambda: len(states) == 3)
    time.sleep(0.05)
    assert [s.sample for s in states] == [0, 1, 2]
    assert states[1].commanded_voltage == states[2].commanded_voltage == 1.0
    pub.publish(command_msg(9.0, 0))                         # a late duplicate: ignored
    pub.publish(command_msg(-1.0, 2))
    assert h.wait_for(lambda: len(states) == 5)
    assert states[3].commanded_voltage == -1.0


def test_plant_lockstep_run_ends_when_its_last_sample_is_answered(h):
    """The last sample (4 of a 4 ms run, a controller tick) waits for its answer like every other.

    Issue 17: the plant ended at that sample's publish, so its final progress line (on which the
    launcher stops the controller) could come before the controller had answered it, and the bag
    then lacked that answer now and then."""
    node = h.add(PlantNode(context=h.ctx, parameter_overrides=[P('mode', 'lockstep'), P('duration', 0.004)]))
    encoders = h.listen(EncoderCounts, 'encoder')
    pub = h.publisher(MotorCommand, 'motor_command')
    h.start()
    for k in (0, 2):
        assert h.wait_for(lambda: any(e.sample == k for e in encoders))
        pub.publish(command_msg(1.0, k))
    assert h.wait_for(lambda: any(e.sample == 4 for e in encoders))
    time.sleep(0.1)
    assert not node.finished.done()                          # waits for the answer to sample 4
    pub.publish(command_msg(1.0, 4))
    assert h.wait_for(lambda: node.finished.done())
    assert node.rig.sample == 4 and node.finished.result() == 0


@pytest.mark.parametrize('clock_readers', [0, 1])
def test_plant_lockstep_starts_once_clock_has_wait_clock_subscribers_readers(h, clock_readers):
    """Two encoder readers and one plant_state reader are there; /clock has none at first. The
    plant asked for `clock_readers` of them (flexcart run asks for the recorder's alone: the PD
    node reads no clock) starts at once with 0, and with 1 only when a /clock reader comes."""
    from rosgraph_msgs.msg import Clock
    node = h.add(PlantNode(context=h.ctx, parameter_overrides=[
        P('mode', 'lockstep'), P('duration', 0.01), P('wait_subscribers', 2),
        P('wait_clock_subscribers', clock_readers)]))
    encoders = h.listen(EncoderCounts, 'encoder')
    h.probe.create_subscription(EncoderCounts, 'encoder', lambda m: None, QOS)   # the second reader
    h.listen(PlantState, 'plant_state')
    h.start()
    assert h.wait_for(lambda: node.pub_encoder.get_subscription_count() == 2
                      and node.pub_state.get_subscription_count() == 1)
    if clock_readers:
        time.sleep(0.3)                              # the lockstep watchdog looked many times
        assert encoders == [] and not node.started
        clocks = h.listen(Clock, '/clock')
        assert h.wait_for(lambda: [e.sample for e in encoders] == [0])
        assert h.wait_for(lambda: len(clocks) == 1)  # and the reader it waited for has sample 0's
    else:
        assert h.wait_for(lambda: [e.sample for e in encoders] == [0])


@pytest.mark.parametrize('arg,name', [('masses:=[0.96, -1.0]', 'masses'), ('rate:=-5.0', 'rate'),
                                      ('mode:=fast', 'mode'), ('controller_rate:=300.0', 'controller_rate'),
                                      ('armature_inductance:=0.0', 'armature_inductance')])
def test_plant_bad_parameter_exits_non_zero_with_one_line_naming_it(arg, name):
    exe = ROOT / 'ros2_ws' / 'install' / 'flexcart_plant' / 'lib' / 'flexcart_plant' / 'plant_node'
    proc = subprocess.run([str(exe), '--ros-args', '-p', arg], capture_output=True, text=True, timeout=60,
                          env={k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'})
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and name in lines[0] and 'Traceback' not in proc.stderr


@pytest.mark.parametrize('package,executable,arg,name,hint', [
    ('flexcart_plant', 'plant_node', 'drop_probabilty:=0.1', 'drop_probabilty', 'drop_probability'),
    ('flexcart_plant', 'plant_node', 'no_such_thing:=1', 'no_such_thing', None),
    ('flexcart_controller', 'pd_controller', 'kpp:=40.0', 'kpp', 'kp')])
def test_a_parameter_the_node_does_not_have_is_refused_in_one_line_with_the_name_it_is_closest_to(
        package, executable, arg, name, hint):
    """ROS 2 keeps a start-up override of an undeclared name and uses it for nothing: a misspelt
    fault (drop_probabilty:=0.1) ran a rig without drops, and said nothing. The nodes refuse it."""
    exe = ROOT / 'ros2_ws' / 'install' / package / 'lib' / package / executable
    proc = subprocess.run([str(exe), '--ros-args', '-p', arg], capture_output=True, text=True, timeout=60,
                          env={k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'})
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and f'parameter {name}:' in lines[0] and 'Traceback' not in proc.stderr, proc.stderr
    assert 'no such parameter' in lines[0]
    if hint:
        assert f'did you mean {hint}?' in lines[0]
    else:
        assert 'did you mean' not in lines[0]


@pytest.mark.parametrize('package, executable', [('flexcart_plant', 'plant_node'),
                                                 ('flexcart_controller', 'pd_controller')])
@pytest.mark.parametrize('ros_args, expected', [
    (['-p', 'kp'], "Couldn't parse parameter override rule: '-p kp'"),
    (['-p', 'kp:=[1,'], "Couldn't parse parameter override rule"),
    (['--bogus'], 'unknown ROS argument --bogus'),
    (['-r'], "Couldn't parse trailing -r flag"),
    (['--params-file', '/nonexistent/flexcart.yaml'], "Couldn't parse params file"),
    (['--params-file', 'SEQUENCE_KEYS'], 'Sequences can only be values and not keys in params')])
def test_ros_arguments_rcl_cannot_parse_are_refused_in_one_line(package, executable, ros_args, expected, tmp_path):
    """rcl parses --ros-args in rclpy.init, before any node exists: its RCLError (or
    UnknownROSArgsError) once came out as a traceback with exit 1."""
    bad_yaml = tmp_path / 'bad.yaml'
    bad_yaml.write_text('a: [\n')
    ros_args = [str(bad_yaml) if a == 'SEQUENCE_KEYS' else a for a in ros_args]
    exe = ROOT / 'ros2_ws' / 'install' / package / 'lib' / package / executable
    proc = subprocess.run([str(exe), '--ros-args', *ros_args], capture_output=True, text=True, timeout=60,
                          env={k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'})
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and 'Traceback' not in proc.stderr, proc.stderr
    assert len(lines) == 1 and lines[0].startswith(f'{executable}: error: ') and expected in lines[0], proc.stderr
    assert '/project/src' not in lines[0]          # rcl's own source locations say nothing to a user


def silent_controller_run(h, plant_state_reader=True):
    """A 0.1 s lockstep plant whose controller answers sample 0 and then dies: (plant, PlantStates
    received, or None without a reader), once the plant has finished."""
    node = h.add(PlantNode(context=h.ctx, parameter_overrides=[
        P('mode', 'lockstep'), P('duration', 0.1), P('lockstep_timeout', 0.2), P('command_timeout', 0.01)]))
    states = h.listen(PlantState, 'plant_state') if plant_state_reader else None
    encoders = h.listen(EncoderCounts, 'encoder')
    pub = h.publisher(MotorCommand, 'motor_command')
    h.start()
    assert h.wait_for(lambda: len(encoders) >= 1)
    pub.publish(command_msg(2.0, 0))                 # the controller answers sample 0, then dies
    assert h.wait_for(lambda: node.finished.done(), timeout=20)
    if states is not None:
        assert h.wait_for(lambda: len(states) == 101)
    return node, states


def test_plant_lockstep_takes_silent_controller_as_lost_and_continues_at_zero_volts(h):
    node, states = silent_controller_run(h)
    assert states[1].voltage == 410 * LSB and not states[1].command_timed_out
    assert all(s.voltage == 0.0 and s.command_timed_out for s in states[3:])


def test_plant_sample_observer_gets_each_samples_ground_truth_as_plant_state_carries_it(h):
    """PlantNode(sample_observer=f): f gets (sample, stamp_ns, state values, timed_out) of every
    sample once, in order, the values the PlantState of that sample carries."""
    seen = []
    node = h.add(PlantNode(context=h.ctx, sample_observer=lambda *a: seen.append(a),
                           parameter_overrides=[P('mode', 'lockstep'), P('duration', 0.01)]))
    states = h.listen(PlantState, 'plant_state')
    encoders = h.listen(EncoderCounts, 'encoder')
    pub = h.publisher(MotorCommand, 'motor_command')
    h.start()
    for k, volts in zip(range(0, 12, 2), (2.0, 2.0, -1.0, 0.5, 0.0, 0.0)):
        assert h.wait_for(lambda: any(e.sample == k for e in encoders))
        pub.publish(command_msg(volts, k))
    assert h.wait_for(lambda: node.finished.done() and len(states) == 11)
    assert [a[0] for a in seen] == list(range(11))
    assert [a[1] for a in seen] == [k * 1_000_000 for k in range(11)]          # k / 1 kHz, in ns
    assert seen[1][2].voltage == seen[2][2].voltage == 410 * LSB               # 2 V through the 12-bit D/A
    for (sample, stamp_ns, s, timed_out), msg in zip(seen, states):
        assert msg.sample == sample and msg.header.stamp.nanosec == stamp_ns
        assert list(msg.position) == s.position and list(msg.velocity) == s.velocity
        assert (msg.current, msg.voltage, msg.commanded_voltage, msg.command_timed_out) == \
            (s.current, s.voltage, s.commanded_voltage, timed_out)


@pytest.mark.parametrize('plant_state_reader', [True, False])
def test_plant_counts_timed_out_samples_with_or_without_a_plant_state_reader(h, plant_state_reader):
    """With no reader the plant packs no PlantState; its deadline counters are the same."""
    node, states = silent_controller_run(h, plant_state_reader)
    # Samples 1-2 run the answer to sample 0; from sample 3 on every sample is at 0 V for want of one.
    assert node.deadline_misses()['timed_out_samples'] == 98
    if plant_state_reader:
        # Sample 0 is flagged too (no command yet) but not counted: nothing was late yet.
        assert [s.sample for s in states if s.command_timed_out] == [0] + list(range(3, 101))


# ----------------------------------------------------------------------------- diagnostics

def test_a_diagnostics_report_no_reader_gets_is_held_so_the_first_one_received_counts_every_miss(h):
    """A match has two sides, discovered apart: the recorder may count itself matched while the
    node's diagnostics writer has not matched it yet, and a report sent then reaches no bag. Before,
    that report still took its interval's misses, and the next one said only "missed since the last
    report: 2" of the run's 5. Now a report with no reader matched (the writer's own count) is held;
    the first one a reader gets covers everything since the start: 3 misses before, 2 after."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from flexcart_runtime.diagnostics import DIAGNOSTICS_QOS, DeadlineDiagnostics
    node = h.add(Node('diag_under_test', context=h.ctx))
    misses = {'late_samples': 3}
    diagnostics = DeadlineDiagnostics(node, lambda: dict(misses), time.time_ns, period=3600.0)
    h.start()
    diagnostics.publish()                              # the 1 s report, with no reader matched
    reports = []
    h.probe.create_subscription(DiagnosticArray, 'diagnostics', reports.append, DIAGNOSTICS_QOS)
    assert h.wait_for(lambda: diagnostics.pub.get_subscription_count() == 1)
    misses['late_samples'] = 5
    diagnostics.publish()
    assert h.wait_for(lambda: len(reports) == 1)
    status = reports[0].status[0]
    assert status.level == DiagnosticStatus.WARN
    assert status.message == 'missed since the last report: 5 late samples'
    assert {v.key: v.value for v in status.values} == {'late_samples': '5'}
    misses['late_samples'] = 6
    diagnostics.publish()
    assert h.wait_for(lambda: len(reports) == 2)
    assert reports[1].status[0].message == 'missed since the last report: 1 late samples'
