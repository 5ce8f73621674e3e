"""Safety on the wire (issue 13): one source owns the motor, faults leave a trace, stale and
implausible input is refused. One test per row of the issue's attack table (the recorder rows
-- every writer recorded, honest metadata after a write failure -- are tested with the recorder).

Node-level tests spin the real nodes in-process (the harness of test_nodes.py); the fault tests
start the installed executables. Expected values are hand-derived: D/A codes of the Q4
(20 V / 4096 = 4.8828125 mV), P-law values Kp * e, the rig's 2.275e-5 m/count.
"""
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

from flexcart_msgs.msg import EncoderCounts, MotorCommand, PlantState

from flexcart_controller.pd_node import PDControllerNode
from flexcart_runtime.node_params import NodeConfigError
from flexcart_plant.plant_node import PlantNode
from flexcart_tools.bags import load_run
from flexcart_tools.graph.launcher import CONTROLLER_EXE, fastdds_profiles_file, pick_domain_id, run_graph

from test_nodes import Harness, P, command_msg, encoder_msg, realtime_plant

ROOT = Path(__file__).resolve().parents[1]
FLEXCART = ROOT / 'tools' / 'flexcart'
RES = 2.275e-5          # m/count
LSB = 20.0 / 4096       # V per D/A code
QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


def stamped(msg, t_ns=None):
    t_ns = time.time_ns() if t_ns is None else t_ns
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
    return msg


def cmd(voltage, source='ctl', sample=0, t_ns=None):
    m = command_msg(voltage, sample)
    m.header.frame_id = source
    return stamped(m, t_ns)


def feed(pub, make, seconds, period=0.005):
    t_end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < t_end:
        pub.publish(make())
        n += 1
        time.sleep(period)
    return n


# ----------------------------------------------------------------------------- ownership

def test_row1_second_pd_controller_is_refused_counted_and_never_reaches_the_dac(h):
    """Two PD controllers on one plant (setpoints +0.01 and -0.02): the first source owns the
    motor; the second's commands are refused, counted in PlantState and never applied."""
    # owner_timeout 30 s: the hand-over after the owner's silence is another test's; at load ~15
    # this process's one executor thread left the owner silent for 0.54 s, and the plant rightly
    # handed the motor over at the default 0.5 s, which failed this test.
    plant = h.add(PlantNode(context=h.ctx, parameter_overrides=[P('mode', 'realtime'), P('rate', 500.0),
                                                                P('wait_subscribers', 2),
                                                                P('owner_timeout', 30.0)]))
    ctl = [h.add(PDControllerNode(context=h.ctx, parameter_overrides=[
        P('mode', 'realtime'), P('rate', 250.0), P('kp', 20.0), P('kd', 1.0), P('setpoint', sp)]))
        for sp in (0.01, -0.02)]
    states = h.listen(PlantState, 'plant_state')
    by_source = {}
    h.probe.create_subscription(MotorCommand, 'motor_command',
                                lambda m: by_source.setdefault(m.header.frame_id, []).append(m.voltage), QOS)
    h.start()
    assert h.wait_for(lambda: len(states) > 500 and states[-1].foreign_commands > 50, timeout=30)
    owner = plant.owner
    assert owner in (ctl[0].source_id, ctl[1].source_id) and ctl[0].source_id != ctl[1].source_id
    other = ctl[1].source_id if owner == ctl[0].source_id else ctl[0].source_id
    time.sleep(0.2)
    applied = {s.commanded_voltage for s in states if not s.command_timed_out}
    owner_values = set(by_source[owner])
    only_other = set(by_source[other]) - owner_values
    assert applied <= owner_values | {0.0}
    assert only_other and not (applied & only_other)
    assert 50 < states[-1].foreign_commands <= plant.foreign     # the second is still sending
    assert states[-1].rejected_commands >= states[-1].foreign_commands
    assert plant.refusals.lines <= 3           # logged, rate-limited (first + one per 2 s)


def test_row2_rogue_publisher_at_1khz_is_refused_and_counted(h):
    node, pub, states = realtime_plant(h, command_timeout=0.1)
    rogue = h.probe.create_publisher(MotorCommand, 'motor_command', QOS)
    feed(pub, lambda: cmd(0.0, 'controller'), 0.2)          # the controller owns the motor
    sent = [0]

    def rogue_loop():                                        # 600 messages paced at 1 kHz
        t0 = time.monotonic()
        for i in range(600):
            rogue.publish(cmd(5.0, ''))                      # `ros2 topic pub`: no frame_id
            sent[0] += 1
            time.sleep(max(0.0, t0 + (i + 1) * 0.001 - time.monotonic()))
    t = threading.Thread(target=rogue_loop)
    t.start()
    feed(pub, lambda: cmd(0.0, 'controller'), 0.6)
    t.join()
    assert h.wait_for(lambda: states[-1].foreign_commands >= 0.9 * sent[0])
    assert sent[0] == 600
    assert all(s.voltage == 0.0 for s in states)             # +5 V never reached the D/A
    assert all(abs(x) < 1e-12 for s in states for x in s.position)
    assert node.owner == 'controller'


def test_another_source_answering_samples_never_published_is_refused_as_foreign(h):
    """The sample bound is the owner's: a second controller following another plant answers that
    plant's samples, and is refused as not owning the motor, as before the bound (judged first,
    it made test_row6's counts depend on which plant that controller happened to follow)."""
    node, pub, states = realtime_plant(h, command_timeout=0.5)
    feed(pub, lambda: cmd(2.0), 0.1)
    for sample in (10**6, 2**63):
        pub.publish(cmd(-3.0, 'other', sample=sample))
    assert h.wait_for(lambda: states[-1].foreign_commands == 2)
    assert states[-1].implausible_commands == 0 and node.owner == 'ctl'


def test_a_source_name_of_a_megabyte_is_logged_shortened(h, capfd):
    """frame_id is the sender's to choose: a refusal once copied a 1 MB one into one log line of
    1,000,210 characters (and the owner's into its 'motor owned by' line)."""
    node, pub, states = realtime_plant(h, command_timeout=0.5)
    huge_owner, huge_stray = 'O' * 1_000_000, 'X' * 1_000_000
    feed(pub, lambda: cmd(0.0, huge_owner), 0.1)
    pub.publish(cmd(1.0, huge_stray))
    assert h.wait_for(lambda: states[-1].foreign_commands == 1)
    assert node.owner == huge_owner                      # the whole name still decides
    err = capfd.readouterr().err
    owned = [ln for ln in err.splitlines() if 'motor owned by' in ln]
    refused = [ln for ln in err.splitlines() if 'refused MotorCommand from a source' in ln]
    assert len(owned) == 1 and len(refused) == 1, err[-2000:]
    assert "'OOOOOOOO" in owned[0] and '(1000000 characters)' in owned[0]
    assert "'XXXXXXXX" in refused[0] and '(1000000 characters)' in refused[0]
    assert max(len(owned[0]), len(refused[0])) < 400


def test_owner_silent_longer_than_owner_timeout_hands_over_to_the_next_source(h):
    node, pub, states = realtime_plant(h, command_timeout=0.05, owner_timeout=0.2)
    feed(pub, lambda: cmd(1.0, 'old'), 0.1)
    time.sleep(0.3)                                           # the owner went away
    feed(pub, lambda: cmd(2.0, 'new'), 0.2)
    assert node.owner == 'new' and node.foreign == 0
    assert states[-1].voltage == 410 * LSB                    # 2.0 V -> code 410


# ----------------------------------------------------------------------------- plausibility

def test_row7_commands_beyond_the_dac_range_are_counted_as_implausible_not_clipped(h):
    node, pub, states = realtime_plant(h, command_timeout=0.5)
    feed(pub, lambda: cmd(2.0), 0.1)
    for v in (1e300, -1e300, 10.5):
        pub.publish(cmd(v))
    assert h.wait_for(lambda: states[-1].implausible_commands == 3)
    time.sleep(0.05)
    assert states[-1].rejected_commands == 3 and states[-1].foreign_commands == 0
    assert all(s.commanded_voltage == 2.0 for s in states if not s.command_timed_out)
    assert states[-1].voltage == 410 * LSB                    # the last valid command, not +-5 V


def test_a_command_answering_a_sample_the_plant_never_published_is_refused_not_a_crash(h):
    """MotorCommand.sample is a uint64 and PlantState.command_sample an int64: 2^63 from the
    owner once ended the realtime plant in struct.error. No controller can answer a sample the
    plant has not yet published, so such a command is implausible."""
    node, pub, states = realtime_plant(h, command_timeout=0.5)
    feed(pub, lambda: cmd(2.0), 0.1)
    for sample in (2**63, 2**64 - 1, 10**9):
        pub.publish(cmd(-3.0, sample=sample))
    assert h.wait_for(lambda: states[-1].implausible_commands == 3)
    n = len(states)
    assert h.wait_for(lambda: len(states) > n + 20)          # the plant runs on
    assert states[-1].rejected_commands == 3
    assert all(s.commanded_voltage == 2.0 for s in states if not s.command_timed_out)
    assert all(0 <= s.command_sample <= s.sample for s in states if s.command_sample != -1)


def test_row8_stamp_sec_minus_2_31_is_refused_and_the_bag_stays_sane(h, tmp_path):
    node, pub, states = realtime_plant(h, command_timeout=0.5)
    feed(pub, lambda: cmd(1.0), 0.1)
    bad = cmd(-3.0)
    bad.header.stamp.sec, bad.header.stamp.nanosec = -2**31, 0
    future = cmd(-3.0, t_ns=time.time_ns() + 3600 * 10**9)
    pub.publish(bad)
    pub.publish(future)
    assert h.wait_for(lambda: states[-1].implausible_commands == 2)
    time.sleep(0.05)
    assert all(s.commanded_voltage == 1.0 for s in states if not s.command_timed_out)
    # The recorder writes such a message with the last sane bag time: start/end stay the run's.
    assert_recorded_within_the_run(tmp_path, bad, future)


def assert_recorded_within_the_run(tmp_path, *odd):
    """Good commands stamped t0, t0 + 1 ms, t0 + 2 ms with `odd` ones between them, through the
    recorder's path (ordering, then the writer): every message in the bag, which starts at t0
    and lasts 2 ms."""
    from rclpy.serialization import serialize_message
    from flexcart_recorder.bag import BagWriter
    from flexcart_recorder.ordering import Orderer
    writer = BagWriter(tmp_path / 'bag')
    rec = Orderer(writer, lambda topic, timeout: {})
    rec.msgtypes['/motor_command'] = 'flexcart_msgs/msg/MotorCommand'
    t0 = time.time_ns()
    for m in (cmd(0.5, t_ns=t0), odd[0], cmd(0.5, t_ns=t0 + 10**6), odd[1], cmd(0.5, t_ns=t0 + 2 * 10**6)):
        rec.add(0, '/motor_command', serialize_message(m), {}, time.monotonic())
    rec.release(time.monotonic(), final=True)
    writer.close()
    import yaml
    info = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['starting_time']['nanoseconds_since_epoch'] == t0
    assert info['duration']['nanoseconds'] == 2 * 10**6
    assert info['message_count'] == 5                         # every message is in the bag


def test_a_stamp_far_behind_the_run_leaves_the_bag_s_start_and_end_the_run_s(tmp_path):
    """`ros2 topic pub` stamps 0; sec -1 with nanosec 2^32-1 reads as +3.29 s. Either, once in a
    realtime run, made the bag start in 1970 (duration 1.8e9 s): only negative stamps and those
    a minute ahead were judged."""
    zero = cmd(0.5, t_ns=0)
    wrapped = cmd(0.5)
    wrapped.header.stamp.sec, wrapped.header.stamp.nanosec = -1, 2**32 - 1
    assert_recorded_within_the_run(tmp_path, zero, wrapped)


def test_row6_interleaved_invalid_messages_are_logged_rate_limited(h, capfd):
    node, pub, states = realtime_plant(h, command_timeout=0.5)
    ctl = h.add(PDControllerNode(context=h.ctx, parameter_overrides=[P('mode', 'lockstep'), P('kd', 0.0)]))
    enc = h.publisher(EncoderCounts, 'encoder')
    assert h.wait_for(lambda: enc.get_subscription_count() >= 2)
    n = 0
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        pub.publish(cmd(float('nan')))
        pub.publish(cmd(1.0))
        enc.publish(encoder_msg(2 * n, [0, 0, 0]))            # 3 carts: refused
        enc.publish(encoder_msg(2 * n, [0, 0]))
        n += 1
        time.sleep(0.002)
    # (The probe's valid samples are refused too, as from another source than the plant the
    # controller follows: counted in ctl.foreign, logged once.)
    h.wait_for(lambda: states[-1].implausible_commands == n and ctl.rejected - ctl.foreign == n)
    assert (states[-1].implausible_commands, ctl.rejected - ctl.foreign) == (n, n)
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines()
             if 'refused' in ln or 'rejected' in ln or 'valid commands again' in ln]
    assert n > 100
    assert len(lines) <= 4, lines                           # not one or two lines per message


def test_row10_setpoint_beyond_the_travel_is_refused_with_the_reason(h):
    node = h.add(PDControllerNode(context=h.ctx, parameter_overrides=[P('mode', 'lockstep')]))
    for bad in (0.45, -0.4, 0.39):
        r = node.set_parameters([P('setpoint', bad)])[0]
        assert not r.successful and 'travel' in r.reason and '0.387' in r.reason
    assert node.set_parameters([P('setpoint', 0.385)])[0].successful
    with pytest.raises(NodeConfigError, match='setpoint'):
        PDControllerNode(context=h.ctx, parameter_overrides=[P('setpoint', 0.45)])


def test_row11_kp_not_positive_is_refused_unless_allow_unstable(h):
    node = h.add(PDControllerNode(context=h.ctx, parameter_overrides=[P('mode', 'lockstep')]))
    for bad in (-200.0, 0.0):
        r = node.set_parameters([P('kp', bad)])[0]
        assert not r.successful and 'allow_unstable' in r.reason
    assert node.get_parameter('kp').value == 20.0 and node.pd.kp == 20.0
    with pytest.raises(NodeConfigError, match='kp'):
        PDControllerNode(context=h.ctx, parameter_overrides=[P('kp', -200.0)])
    ok = h.add(PDControllerNode(context=h.ctx, parameter_overrides=[P('kp', -200.0), P('allow_unstable', True)]))
    assert ok.pd.kp == -200.0


def test_row12_integer_values_for_double_parameters_are_accepted(h):
    node = h.add(PDControllerNode(context=h.ctx, parameter_overrides=[P('mode', 'lockstep'), P('kp', 30),
                                                                      P('kd', 0)]))
    assert node.kp == 30.0 and isinstance(node.get_parameter('kp').value, float)
    r = node.set_parameters([Parameter('kp', Parameter.Type.INTEGER, 40)])[0]
    assert r.successful, r.reason
    assert node.get_parameter('kp').value == 40.0 and isinstance(node.get_parameter('kp').value, float)
    assert node.pd.kp == 40.0
    # Over the parameter service, as `ros2 param set /flexcart_pd_controller kp 50` sends it.
    from rcl_interfaces.srv import SetParameters
    from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
    client = h.probe.create_client(SetParameters, '/flexcart_pd_controller/set_parameters')
    h.start()
    assert client.wait_for_service(timeout_sec=10)
    req = SetParameters.Request(parameters=[ParameterMsg(name='kp', value=ParameterValue(
        type=ParameterType.PARAMETER_INTEGER, integer_value=50))])
    fut = client.call_async(req)
    assert h.wait_for(fut.done)
    assert fut.result().results[0].successful, fut.result().results[0].reason
    assert node.pd.kp == 50.0


def test_row13_use_sim_time_is_refused_in_realtime(h):
    with pytest.raises(NodeConfigError, match='use_sim_time'):
        PDControllerNode(context=h.ctx, parameter_overrides=[P('mode', 'realtime'), P('use_sim_time', True)])
    with pytest.raises(NodeConfigError, match='use_sim_time'):
        PlantNode(context=h.ctx, parameter_overrides=[P('mode', 'realtime'), P('use_sim_time', True)])
    node = h.add(PDControllerNode(context=h.ctx, parameter_overrides=[P('mode', 'realtime')]))
    r = node.set_parameters([P('use_sim_time', True)])[0]
    assert not r.successful and 'realtime' in r.reason
    assert node.get_parameter('use_sim_time').value is False


def test_bytes_that_are_no_motor_command_are_refused_counted_and_never_reach_the_dac(h):
    """A writer on motor_command whose bytes are no MotorCommand (a truncated or foreign message):
    refused, counted as implausible in PlantState, logged; the last valid command stays applied.
    (rmw drops such bytes silently when a message object is taken: no count, no trace.)"""
    node, pub, states = realtime_plant(h, command_timeout=0.5)
    feed(pub, lambda: cmd(2.0), 0.1)
    for data in (b'junk', b'\x00\x01\x00\x00\xff\xff', b'\x00\x01\x00\x00' + b'\x00' * 4 + b'\xff\xff\xff\x7f'):
        pub.publish(data)                                     # rclpy sends bytes as they are
    assert h.wait_for(lambda: states[-1].implausible_commands == 3)
    time.sleep(0.05)
    assert states[-1].rejected_commands == 3 and states[-1].foreign_commands == 0
    assert all(s.commanded_voltage == 2.0 for s in states if not s.command_timed_out)
    assert states[-1].voltage == 410 * LSB                    # 2 V on the Q4's D/A: code 410


def _p_controller_after_sample_0(h):
    """A lockstep P controller (Kp 20 V/m, setpoint 0.01 m) that has answered sample 0:
    (node, the commands heard, the encoder publisher)."""
    node = h.add(PDControllerNode(context=h.ctx, parameter_overrides=[P('mode', 'lockstep'), P('kd', 0.0),
                                                                      P('setpoint', 0.01)]))
    commands = h.listen(MotorCommand, 'motor_command')
    pub = h.publisher(EncoderCounts, 'encoder')
    h.start()
    assert h.wait_for(lambda: pub.get_subscription_count() >= 1 and node.pub.get_subscription_count() >= 1)
    pub.publish(encoder_msg(0, [0, 0]))
    assert h.wait_for(lambda: len(commands) == 1)
    return node, commands, pub


def test_bytes_that_are_no_encoder_counts_are_refused_and_counted_by_the_controller(h):
    node, commands, pub = _p_controller_after_sample_0(h)
    pub.publish(b'\x00\x01\x00\x00\x00\x00')
    pub.publish(b'\x00\x01\x00\x00' + b'\x00' * 8 + b'\xff\xff\xff\x7f')   # a frame_id 2 GB long
    assert h.wait_for(lambda: node.implausible == 2)
    assert node.rejected == 2
    pub.publish(encoder_msg(2, [0, 100]))
    assert h.wait_for(lambda: len(commands) == 2)
    assert [c.sample for c in commands] == [0, 2]
    assert commands[1].voltage == pytest.approx(20.0 * (0.01 - 100 * RES), rel=1e-12)


def test_row9_encoder_counts_2_31_are_refused_by_the_controller(h):
    node, commands, pub = _p_controller_after_sample_0(h)
    pub.publish(encoder_msg(2, [2**31 - 1, -2**31]))          # beyond the travel
    pub.publish(encoder_msg(4, [0, 2000]))                     # 45.5 mm in 4 ms: 11 m/s
    assert h.wait_for(lambda: node.implausible == 2)
    pub.publish(encoder_msg(6, [0, 100]))                      # 2.3 mm in 6 ms: plausible
    assert h.wait_for(lambda: len(commands) == 2)
    time.sleep(0.05)
    assert [c.sample for c in commands] == [0, 6]
    assert commands[1].voltage == pytest.approx(20.0 * (0.01 - 100 * RES), rel=1e-12)


def _write_bag(path, counts_passive, meta):
    """A small recorder-like bag: 1 kHz plant_state/encoder, commands every 2nd sample."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from flexcart_recorder.msgdefs import typestore
    ts = typestore()
    E, C, S = (ts.types[f'flexcart_msgs/msg/{n}'] for n in ('EncoderCounts', 'MotorCommand', 'PlantState'))
    Time, Header = ts.types['builtin_interfaces/msg/Time'], ts.types['std_msgs/msg/Header']
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        for k, v in meta.items():
            w.set_custom_data(k, v)
        ce = w.add_connection('/encoder', 'flexcart_msgs/msg/EncoderCounts', typestore=ts)
        cc = w.add_connection('/motor_command', 'flexcart_msgs/msg/MotorCommand', typestore=ts)
        cs = w.add_connection('/plant_state', 'flexcart_msgs/msg/PlantState', typestore=ts)
        for k, c in enumerate(counts_passive):
            t = k * 10**6
            hd = Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id='')
            w.write(ce, t, ts.serialize_cdr(E(header=hd, sample=k, counts=np.array([0, c], dtype=np.int32)),
                                            'flexcart_msgs/msg/EncoderCounts'))
            x = float(min(c, 10000) * RES)
            w.write(cs, t, ts.serialize_cdr(S(
                header=hd, sample=k, position=np.array([0.0, x]), velocity=np.zeros(2), current=0.0,
                voltage=0.0, power=0.0, commanded_voltage=0.0, at_end_stop=np.zeros(2, dtype=bool),
                command_timed_out=False, rejected_commands=0, foreign_commands=0, implausible_commands=0,
                command_sample=-1, command_age=math.nan), 'flexcart_msgs/msg/PlantState'))
            if k % 2 == 0:
                w.write(cc, t, ts.serialize_cdr(C(header=hd, voltage=0.0, sample=k), 'flexcart_msgs/msg/MotorCommand'))


def test_row9_analyze_says_a_bag_with_encoder_counts_2_31_is_implausible(tmp_path):
    counts = [min(k, 440) for k in range(1000)]              # a plausible 0.44 count/sample ramp...
    counts[500] = 2**31 - 1
    counts[501] = -2**31                                      # ...with +-2^31 in it
    meta = {'setpoint': '0.01', 'recording': 'complete', 'mode': 'lockstep', 'plant_rate': '1000.0',
            'controller_rate': '500.0', 'duration': '0.999', 'kp': '20.0', 'kd': '1.0'}
    _write_bag(tmp_path / 'bad', counts, meta)
    out = subprocess.run([str(FLEXCART), 'analyze', str(tmp_path / 'bad')], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode != 0
    err = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and 'implausible' in err[0] and '2147483648' in err[0] and 'Traceback' not in out.stderr
    assert 'OS' not in out.stdout and 'sse' not in out.stdout   # no figures
    # The same bag without the +-2^31 samples is analysed.
    counts[500], counts[501] = counts[499], counts[499]
    _write_bag(tmp_path / 'good', counts, meta)
    out = subprocess.run([str(FLEXCART), 'analyze', str(tmp_path / 'good')], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert 'implausible' not in out.stdout + out.stderr


# ----------------------------------------------------------------------------- faults

def test_row3_controller_sigkilled_under_run_safe_stop_in_bag_message_and_analyze(tmp_path):
    """`flexcart run` realtime, the controller SIGKILLed 2 s after the plant's first sample: the run fails naming it
    and the signal; the bag holds the plant reaching 0 V (command_timeout 50 ms after the last
    command) and the carts at rest; `flexcart analyze` reports the fault."""
    bag = tmp_path / 'kill'
    domain = pick_domain_id()
    # A probe on the run's domain: the kill comes 2 s after the plant's first sample.
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    ex = SingleThreadedExecutor(context=ctx)
    probe = Node('kill_probe', context=ctx)
    ex.add_node(probe)
    running = threading.Event()
    probe.create_subscription(PlantState, 'plant_state', lambda m: running.set(), QOS)
    spin = threading.Thread(target=ex.spin, daemon=True)
    spin.start()
    record = {}

    def killer():
        import psutil
        if not running.wait(120):
            return
        time.sleep(2.0)
        for child in psutil.Process().children(recursive=True):
            try:
                if any('pd_controller' in part for part in child.cmdline()):
                    record['t_ns'] = time.time_ns()
                    child.send_signal(signal.SIGKILL)
            except psutil.Error:
                continue
    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    try:
        result = run_graph(20.0, 1.0, 0.03, 20.0, mode='realtime', bag=bag, progress=False, domain_id=domain)
    finally:
        thread.join(5)
        ex.shutdown()
        spin.join(5)
        probe.destroy_node()
        rclpy.shutdown(context=ctx)
    assert 't_ns' in record
    assert result.failed == 'controller'
    assert 'killed by SIGKILL' in result.message and 'safe stop' in result.message
    assert 'INFO' not in result.message and 'encoder samples again' not in result.message
    assert result.returncodes['controller'] == -signal.SIGKILL
    data = load_run(bag)
    st, c = data.state, data.command
    t0_ns = int(st['stamp'][0])
    # The dead controller's last command: the last one in the bag (it is the only commanding
    # node, and a SIGKILLed process sends nothing more). Not "the last stamped before the test
    # took its time": the killer reads the clock before it signals, and a command sent in
    # between (one failed run: 0.1 ms later) was applied for its full command_timeout.
    t_last = c['t'].max()
    assert (c['stamp'].max() - record['t_ns']) * 1e-9 < 0.05    # sent before the kill landed
    after = st['t'] > t_last
    zero = after & st['timed_out'] & (st['voltage'] == 0.0)
    assert zero.any(), 'the bag does not show the plant at 0 V'
    t_zero = st['t'][np.argmax(zero)]
    # command_timeout 0.05 s by the command's stamp: no sample stamped later applies it (one
    # plant period of slack); the first 0 V sample within 0.1 s more of scheduling on a shared,
    # loaded 2-core machine (a stalled plant steps, and stamps, late).
    late = (st['t'] > t_last + 0.05 + 0.001) & ~st['timed_out']
    assert not late.any()
    assert 0.05 <= t_zero - t_last <= 0.05 + 0.1
    assert np.all(st['voltage'][st['t'] >= t_zero] == 0.0)
    # The carts come to rest within the safe-stop window (1.05 s): below 1 mm/s at the end.
    assert np.abs(st['velocity'][-20:]).max() < 1e-3
    assert st['t'][-1] - t_zero >= 0.9
    # analyze reports the fault: which node, how, when, time to 0 V.
    out = subprocess.run([str(FLEXCART), 'analyze', str(bag)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    fault = [ln for ln in out.stdout.splitlines() if ln.startswith('FAULT:')]
    assert len(fault) == 1 and 'controller killed by SIGKILL' in fault[0]
    assert f'{1e3 * (t_zero - t_last):.1f} ms after the last command' in fault[0]
    detected = (record['t_ns'] - t0_ns) * 1e-9
    assert 'detected at' in fault[0] and 'at rest' in fault[0]
    shown = float(fault[0].split('detected at ')[1].split(' s')[0])
    assert detected - 0.01 <= shown <= detected + 0.5          # the launcher polls every 20 ms


def _env(domain):
    profiles = fastdds_profiles_file(Path(tempfile.mkdtemp(prefix='flexcart-safety-')))
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    env.update(ROS_DOMAIN_ID=domain, RMW_FASTRTPS_PUBLICATION_MODE='SYNCHRONOUS',
               FASTRTPS_DEFAULT_PROFILES_FILE=str(profiles), FASTDDS_DEFAULT_PROFILES_FILE=str(profiles))
    return env


def test_row4_controller_sigstopped_acts_on_no_stale_sample_and_restarts_without_kick():
    """The probe plays the plant (1 kHz encoder samples, stamped); the real pd_controller is
    SIGSTOPped 0.5 s while the passive cart 'moves' 4.55 mm. After SIGCONT: no command computed
    from a sample older than one controller period (2 ms), and the first command is the P law
    at the new error (Kp * e), no derivative kick from the PD state frozen across the gap."""
    domain = str(pick_domain_id())
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=int(domain))
    ex = SingleThreadedExecutor(context=ctx)
    node = Node('probe_plant', context=ctx)
    ex.add_node(node)
    commands = []
    node.create_subscription(MotorCommand, 'motor_command', lambda m: commands.append((time.time_ns(), m)), QOS)
    enc = node.create_publisher(EncoderCounts, 'encoder', QOS)
    spin = threading.Thread(target=ex.spin, daemon=True)
    spin.start()
    ctl = subprocess.Popen([str(CONTROLLER_EXE), '--ros-args', '-p', 'mode:=realtime', '-p', 'kp:=20.0',
                            '-p', 'kd:=1.0', '-p', 'setpoint:=0.01', '-p', 'encoder_timeout:=0.1'],
                           env=_env(domain), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    stamps = {}
    passive = [0]
    stop = threading.Event()

    def plant():
        k = 0
        while not stop.is_set():
            m = stamped(encoder_msg(k, [0, passive[0]]))
            stamps[k] = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            enc.publish(m)
            k += 1
            time.sleep(0.001)
    feeder = threading.Thread(target=plant, daemon=True)
    try:
        t0 = time.monotonic()
        while enc.get_subscription_count() < 1 and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        feeder.start()
        t0 = time.monotonic()
        while not any(m.voltage != 0.0 for _, m in commands) and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        time.sleep(0.5)
        ctl.send_signal(signal.SIGSTOP)
        passive[0] = 200                                   # 4.55 mm while stopped
        time.sleep(0.5)
        t_cont = time.time_ns()
        ctl.send_signal(signal.SIGCONT)
        time.sleep(0.5)
    finally:
        stop.set()
        ctl.send_signal(signal.SIGCONT)
        ctl.send_signal(signal.SIGINT)
        out = ctl.communicate(timeout=10)[0]
        ex.shutdown()
        spin.join(5)
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    stamp_of = lambda m: m.header.stamp.sec * 10**9 + m.header.stamp.nanosec  # noqa: E731
    resumed = [m for _, m in commands if stamp_of(m) > t_cont]
    assert len(resumed) > 100, out
    acted = [m for m in resumed if m.voltage != 0.0]
    ages = [(stamp_of(m) - stamps[m.sample]) * 1e-9 for m in acted]
    assert max(ages) <= 0.002 + 1e-4, sorted(ages)[-10:]       # one controller period (+ rounding)
    first = acted[0]
    e = 0.01 - 200 * RES
    assert first.voltage == pytest.approx(20.0 * e, abs=1e-9), (first.voltage, 20.0 * e)
    assert 'PD restarted after a' in out


# ----------------------------------------------------------------------------- realtime under load

def _busy_loops(n=2, seconds=60):
    # Background load at nice 19, as on a rig PC: they take every idle cycle of both cores, and
    # the graph (nice 0) preempts them. (At nice 0 they take a fair share from the plant.)
    code = f'import os, time\nos.nice(19)\nt = time.monotonic() + {seconds}\nwhile time.monotonic() < t: pass\n'
    return [subprocess.Popen([sys.executable, '-c', code]) for _ in range(n)]


def test_realtime_under_load_applies_fresh_newest_commands_and_follows_the_lockstep_response(tmp_path):
    """Issue 10 item 7: two busy-loop processes (bounded: 60 s, killed at the end) load both
    cores while a realtime graph runs (Kp 50, Kd 2: a loop that is sensitive to delay).

    Always checked, from PlantState in the bag: every sample applies a command no older than
    command_timeout by its stamp, or 0 V; the applied command never goes back to an older one
    (the newest wins, no backlog worked through oldest first).

    When the plant process kept to its schedule (no gap between sample stamps longer than
    command_timeout; the machine, 2 cores shared by six sessions at load average 12, stalled it
    for up to 1.6 s in some runs, and no command path can make catch-up steps right), also: the
    overshoot of the passive cart is within 20 percentage points of the lockstep run's, its
    final value within 1 mm. Tolerance, from the offline loop (the project's Rig and DiscretePD,
    the command delayed by a constant d, 3 s): lockstep overshoot 5.6 %; d = 5 ms 5.9 %,
    10 ms 6.0 %, 20 ms 8.4 %, 50 ms 23.4 %, 100 ms 50.1 %: 20 pp admits the ages of a realtime
    loop on this machine (p50 2-11 ms, p99 up to command_timeout) and fails for the stale
    backlog (100-295 ms, +44 pp and more) issue 10 measured. Measured with this code, loaded:
    5.0, 5.0, 5.5, 6.8, 7.9, 20.0 % (lockstep 5.6). Compared by sample index, not by stamp."""
    kp, kd, step = 50.0, 2.0, 0.01
    lock = run_graph(kp, kd, step, 3.0, mode='lockstep', bag=tmp_path / 'lock', progress=False)
    assert lock.ok, lock.message
    busy = _busy_loops()
    try:
        rt = run_graph(kp, kd, step, 3.0, mode='realtime', bag=tmp_path / 'rt', progress=False)
    finally:
        for p in busy:
            p.kill()
            p.wait()
    assert rt.ok, rt.message
    a, b = load_run(tmp_path / 'lock'), load_run(tmp_path / 'rt')
    st = b.state
    applied = ~st['timed_out'][1:]
    age = st['command_age'][1:]
    assert applied.mean() > 0.5
    assert np.all(np.isfinite(age[applied])) and np.all(age[applied] <= 0.05 + 1e-9)
    assert np.all(st['commanded_voltage'][1:][~applied] == 0.0)
    assert np.all(st['command_sample'][1:][applied] >= 0)
    assert np.all(np.diff(st['command_sample'][1:][applied]) >= 0)       # never an older command
    # The step's derivative kick: Kd (1 - a) / dt * step + Kp * step = 2 * 164.84 * 0.01 + 50 * 0.01
    # = 3.80 V (3.799 after the D/A) at the first sample, in lockstep; in realtime the controller's
    # first non-zero command is that kick too (issue 10: the plant then lost it behind queued 0 V
    # commands; now the newest command wins, checked above).
    assert np.abs(a.state['voltage']).max() == pytest.approx(3.80, abs=0.01)
    first = b.command['voltage'][b.command['voltage'] != 0.0][0]
    assert first == pytest.approx(2 * 164.8399769821804 * 0.01 + 50 * 0.01, rel=1e-9)
    stall = float(np.diff(st['t']).max())
    if stall > 0.05:
        pytest.skip(f'plant stalled {1e3 * stall:.0f} ms by the machine: response comparison not meaningful '
                    f'(invariants above checked)')
    ya = a.state['position'][:, -1] - a.state['position'][0, -1]
    yb = np.interp(a.state['sample'], st['sample'], st['position'][:, -1] - st['position'][0, -1])
    os_a = (ya.max() - step) / step * 100
    os_b = (yb.max() - step) / step * 100
    assert abs(os_a - os_b) <= 20.0, (os_a, os_b)
    assert abs(ya[-1] - yb[-1]) <= 0.001


# ----------------------------------------------------------------------------- beyond the table

@pytest.mark.parametrize('form', ['filtered-derivative', 'filtered-pd'])
def test_pd_restart_gives_the_p_law_at_the_present_error_without_a_kick(form):
    from flexcart_core.pd import DiscretePD
    pd = DiscretePD(20.0, 1.0, tau=0.005, dt=0.002, form=form)
    for y in (0.0, 0.001, 0.003):
        pd.update(0.01, y)
    pd.restart(0.01, 0.0075)
    # At rest at e = 0.0025 m: the filtered error is e, the filtered derivative 0.
    assert pd.update(0.01, 0.0075) == pytest.approx(20.0 * 0.0025, rel=1e-12)
    assert pd.update(0.01, 0.0075) == pytest.approx(20.0 * 0.0025, rel=1e-12)


def test_controller_follows_one_plant_and_refuses_a_second_ones_samples(h):
    node = h.add(PDControllerNode(context=h.ctx, parameter_overrides=[P('mode', 'lockstep'), P('kd', 0.0),
                                                                      P('setpoint', 0.01)]))
    commands = h.listen(MotorCommand, 'motor_command')
    pub = h.publisher(EncoderCounts, 'encoder')
    h.start()
    assert h.wait_for(lambda: pub.get_subscription_count() >= 1 and node.pub.get_subscription_count() >= 1)

    def sample(k, counts, source):
        m = encoder_msg(k, counts)
        m.header.frame_id = source
        return m
    pub.publish(sample(0, [0, 0], 'plant-a'))
    assert h.wait_for(lambda: len(commands) == 1)
    pub.publish(sample(2, [0, 200], 'plant-b'))              # another graph's plant
    assert h.wait_for(lambda: node.foreign == 1)
    pub.publish(sample(2, [0, 100], 'plant-a'))
    assert h.wait_for(lambda: len(commands) == 2)
    time.sleep(0.05)
    assert [c.sample for c in commands] == [0, 2]
    assert commands[1].voltage == pytest.approx(20.0 * (0.01 - 100 * RES), rel=1e-12)
    assert node.plant_source == 'plant-a'


def test_the_controller_s_refusals_are_in_its_diagnostics_and_analyze_prints_them(h):
    """The controller counted the samples it refused, and said so in its log only: no trace in a
    bag. Its diagnostics now carry the counts (not as deadline misses), and analyze prints them."""
    from diagnostic_msgs.msg import DiagnosticArray
    node, commands, pub = _p_controller_after_sample_0(h)
    reports = h.listen(DiagnosticArray, 'diagnostics')
    pub.publish(encoder_msg(2, [0, 0, 0]))                        # 3 carts: refused
    pub.publish(encoder_msg(2, [2**31 - 1, 0]))                    # beyond the travel: implausible
    assert h.wait_for(lambda: node.rejected == 2)

    def values():
        for r in reversed(reports):
            for st in r.status:
                v = {kv.key: kv.value for kv in st.values}
                if 'refused_samples' in v:
                    return v, st
        return None, None
    assert h.wait_for(lambda: values()[0] is not None and values()[0]['refused_samples'] == '2', timeout=10)
    v, st = values()
    assert v['implausible_samples'] == '1' and v['samples_from_another_plant'] == '0'
    assert 'refused' not in st.message                           # no deadline was missed
    from flexcart_tools.commands.analyze import print_deadlines, print_refused_samples
    report = {'flexcart_pd_controller': {'reports': 3, 'warnings': 0, 't': 1.0, 'skipped_ticks': 0,
                                         'refused_samples': 2, 'implausible_samples': 1,
                                         'samples_from_another_plant': 0}}
    import contextlib
    import io
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        print_refused_samples(report)
        print_deadlines(report)
    text = out.getvalue()
    assert 'refused encoder samples: 2 by flexcart_pd_controller (1 implausible, 0 from another plant)' in text
    assert 'deadlines flexcart_pd_controller: 0 skipped ticks\n' in text
