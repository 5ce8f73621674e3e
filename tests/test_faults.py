"""Faults the graph survives: a dying controller or plant, dropped encoder samples, end stops.

The realtime tests start the installed node executables as processes on this test process's
ROS domain and watch them from an in-process probe node.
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
from rclpy.qos import QoSProfile, ReliabilityPolicy

from flexcart_msgs.msg import MotorCommand, PlantState

from flexcart_tools.bags import load_run
from flexcart_tools.analysis import analyze_run
from flexcart_tools.graph.launcher import CONTROLLER_EXE, PLANT_EXE, fastdds_profiles_file, pick_domain_id, run_graph
from flexcart_tools.graph.processes import popen_holding_stop_signals

from interrupt import ctrl_c_when

QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
TRAVEL_HALF = 0.814 / 2


# A domain of their own for the realtime fault tests: a participant SIGKILLed by an earlier test
# (the recorder in test_bags) lingers on the test process's domain until its DDS lease expires.
FAULT_DOMAIN = str(pick_domain_id())


_PROFILES = fastdds_profiles_file(Path(tempfile.mkdtemp(prefix='flexcart-faults-')))


def _env():
    # The nodes as the launcher runs them: own domain, the launcher's Fast DDS profile.
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    env.update(ROS_DOMAIN_ID=FAULT_DOMAIN, RMW_FASTRTPS_PUBLICATION_MODE='SYNCHRONOUS',
               FASTRTPS_DEFAULT_PROFILES_FILE=str(_PROFILES), FASTDDS_DEFAULT_PROFILES_FILE=str(_PROFILES))
    return env


def _start(exe, *params):
    argv = [str(exe), '--ros-args'] + [x for p in params for x in ('-p', p)]
    return subprocess.Popen(argv, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.stdout.read()


class Probe:
    """An in-process node recording plant_state and motor_command with arrival times."""

    def __init__(self):
        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx, domain_id=int(FAULT_DOMAIN))
        self.node = rclpy.create_node('fault_probe', context=self.ctx)
        self.states, self.commands = [], []
        self.node.create_subscription(PlantState, 'plant_state',
                                      lambda m: self.states.append((time.monotonic(), m)), QOS)
        self.node.create_subscription(MotorCommand, 'motor_command',
                                      lambda m: self.commands.append((time.monotonic(), m)), QOS)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.thread = threading.Thread(target=self.ex.spin, daemon=True)
        self.thread.start()

    def wait_for(self, predicate, timeout):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if predicate():
                return True
            time.sleep(0.01)
        return False

    def close(self):
        self.ex.shutdown()
        self.thread.join(5)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture
def probe():
    p = Probe()
    yield p
    p.close()


# 250 Hz plant and controller: few enough messages for the in-process probe to keep up with
# on a loaded machine (its arrival times are not used for timing; the plant's stamps are).
RATE = 'rate:=250.0'


def _controller(setpoint):
    return _start(CONTROLLER_EXE, 'mode:=realtime', 'kp:=20.0', 'kd:=1.0', f'setpoint:={setpoint!r}',
                  'encoder_timeout:=0.1', RATE)


def _stamp(msg):
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def test_controller_killed_plant_goes_to_zero_volts_within_command_timeout_and_restart_resumes(probe):
    plant = _start(PLANT_EXE, 'mode:=realtime', 'command_timeout:=0.05', 'wait_subscribers:=0', RATE)
    controller = _controller(0.01)
    try:
        def controlled():
            return len(probe.states) > 10 and not probe.states[-1][1].command_timed_out
        assert probe.wait_for(controlled, 30), 'control never started'
        time.sleep(1.5)
        controller.kill()
        t_kill = time.time()                  # system clock, like the plant's stamps
        controller.wait(5)
        assert probe.wait_for(lambda: probe.states[-1][1].command_timed_out, 5)
        after = [m for _, m in probe.states if _stamp(m) > t_kill]
        first_zero = next(_stamp(m) for m in after if m.command_timed_out and m.voltage == 0.0)
        # 0.05 s command timeout; allow 0.1 s of scheduling on a shared 2-core machine.
        assert first_zero - t_kill < 0.15
        time.sleep(1.5)      # carts coast to rest under the spring/damper and friction
        late = [m for t, m in probe.states[-100:]]
        assert all(m.voltage == 0.0 and m.command_timed_out for m in late)
        assert all(abs(v) < 2e-3 for m in late for v in m.velocity)
        assert all(math.isfinite(x) and abs(x) <= TRAVEL_HALF for m in late for x in m.position)
        x_rest = late[-1].position[-1]
        # The plant starts every cart at initial_position = 0 m (the encoder zero). Not the probe's
        # first state: the probe may discover the plant only after the first controller moved the cart.
        start = 0.0
        # A SIGKILLed process leaves its Fast DDS shared-memory port behind: clean the zombies, as an
        # operator would before a restart.
        subprocess.run([str(Path(sys.executable).parent / 'fastdds'), 'shm', 'clean'], capture_output=True,
                       timeout=30)
        # Restart with a new setpoint 2 cm from the start: control resumes and moves the cart there.
        controller = _controller(0.02)
        # Resumed once the new controller has discovered the plant's encoder (it commands 0 V
        # until its first sample) and its commands drive the motor again.
        def resumed():
            m = probe.states[-1][1]
            return not m.command_timed_out and m.voltage != 0.0
        assert probe.wait_for(resumed, 60), 'no resume'
        reached = probe.wait_for(lambda: probe.states[-1][1].position[-1] - start > 0.018, 10)
        last = probe.states[-1][1]
        assert reached, (f'passive cart at {last.position[-1] - start:.5f} m from the start, '
                         f'{last.voltage} V, timed out {last.command_timed_out}, {len(probe.states)} states')
        assert probe.states[-1][1].position[-1] > x_rest + 0.005
    finally:
        _stop(controller)
        _stop(plant)


def test_controller_keeps_commanding_zero_volts_at_its_rate_through_repeated_plant_kills(probe):
    """The plant is SIGKILLed four times under one controller; after each kill the controller goes
    on publishing at its rate, 0 V once encoder_timeout has passed, and says so.

    Issue 17: in 1 of ~8 full-suite runs not one command reached the probe for 2 s after a kill.
    gdb of the silent controller: its publishing thread in pthread_mutex_timedlock under Fast DDS's
    SharedMemManager::Port::try_push, i.e. the dead plant had died holding the mutex of its own
    shared-memory port, and every send to that port waited out a 1 s lock timeout under the
    participant's send lock (reproduced by bench-style kill loops: 2 stalls in 30 kills). The nodes
    now carry user data over UDP (rosenv.fastdds_profiles); this test kills often enough, at
    varied moments, to catch a return of that stall (> 1 s without a command).
    """
    rate = 250.0
    controller = _controller(0.05)     # 20 * 0.05 = 1 V while the cart is far from the setpoint
    plant = None
    try:
        for round_ in range(4):
            plant = _start(PLANT_EXE, 'mode:=realtime', 'wait_subscribers:=0', RATE)
            t_plant = time.time()
            assert probe.wait_for(lambda: any(m.voltage != 0.0 and _stamp(m) > t_plant
                                              for _, m in probe.commands[-5:]), 60), f'round {round_}: no control'
            time.sleep(0.2 + 0.15 * round_)
            plant.kill()
            t_kill = time.time()
            plant.wait(5)
            time.sleep(2.0)
            # From encoder_timeout (0.1 s) plus one tick after the kill to 2 s after it.
            window = (t_kill + 0.2, t_kill + 1.9)
            late = sorted(_stamp(m) for _, m in probe.commands if window[0] < _stamp(m) < window[1])
            expected = rate * (window[1] - window[0])
            # Its rate, with room for ticks skipped on a loaded machine: at least half of them.
            assert len(late) > 0.5 * expected, f'round {round_}: {len(late)} commands of {expected:.0f}'
            gaps = np.diff([window[0]] + late + [window[1]])
            assert gaps.max() < 0.5, f'round {round_}: the controller went silent for {gaps.max():.2f} s'
            assert all(m.voltage == 0.0 for _, m in probe.commands if _stamp(m) > window[0])
    finally:
        out = _stop(controller)
        if plant is not None:
            _stop(plant)
    assert out.count('no encoder sample for 0.1 s: commanding 0 V') >= 4


def _bag_commands(bag):
    """(header stamp s, voltage) of every MotorCommand in the recorder's MCAP bag."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    out = []
    with open(next(Path(bag).glob('*.mcap')), 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, m in reader.iter_decoded_messages(log_time_order=False):
            if channel.topic == '/motor_command':
                out.append((m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec, m.voltage))
    return out


def test_commands_a_stalled_recorder_lacks_when_the_controller_stops_still_reach_its_bag(probe, tmp_path):
    """A recorder that is behind when the controller stops still gets every command in its bag.

    Issue 17: in a lockstep run at load ~13 the bag lacked the controller's last 109 commands
    although the controller had sent all 1501 (and the plant had received them): the recorder was
    behind, and the controller deleted its writer at once on SIGINT, before the writer had
    repaired what the recorder still lacked. Here the recorder is stopped (SIGSTOP, as a starved
    process is) for 1 s while the 500 Hz controller publishes: more datagrams than its socket
    buffer holds, so it needs repairs. The controller gets SIGINT while the recorder still stands
    still, the recorder goes on 0.3 s later; every command the probe (which kept up) received must
    be in the bag. The controller waits (bounded) for its readers' acknowledgements before its
    writer goes, so it is still there to repair.
    """
    bag = tmp_path / 'bag'
    recorder = subprocess.Popen([sys.executable, '-m', 'flexcart_recorder.recorder', '--bag', str(bag),
                                 '--topics', 'motor_command'], env=_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    controller = None
    try:
        assert recorder.stdout.readline().strip() == 'recorder: ready'
        # Realtime without a plant: 0 V ("no encoder sample") at its 500 Hz rate.
        controller = _start(CONTROLLER_EXE, 'mode:=realtime', 'encoder_timeout:=0.1')
        assert recorder.stdout.readline().strip() == 'recorder: matched /motor_command'
        assert probe.wait_for(lambda: len(probe.commands) > 100, 30), 'no commands'
        time.sleep(0.5)
        recorder.send_signal(signal.SIGSTOP)
        time.sleep(1.0)
        controller.send_signal(signal.SIGINT)
        time.sleep(0.3)
        recorder.send_signal(signal.SIGCONT)
        controller.wait(10)
        assert controller.returncode == 0, controller.stdout.read()
    finally:
        recorder.send_signal(signal.SIGCONT)
        if controller is not None:
            _stop(controller)
        out = _stop(recorder)
    assert recorder.returncode == 0, out
    recorded = {t for t, _ in _bag_commands(bag)}
    # From the recorder's first command on: the controller's writer may match the recorder's
    # reader a moment after the reader matched it (discovery runs both ways), and what it sent
    # before that was never meant for the recorder (volatile).
    sent = {_stamp(m) for _, m in probe.commands if _stamp(m) >= min(recorded)}
    missing = sorted(sent - recorded)
    assert not missing, (f'{len(missing)} of {len(sent)} commands missing from the bag, '
                         f'{missing[0]:.3f} .. {missing[-1]:.3f} (last sent {max(sent):.3f})')


def test_lockstep_run_with_10_percent_encoder_drops_still_meets_the_spec(tmp_path):
    result = run_graph(20.0, 1.0, 0.01, 6.0, bag=tmp_path / 'drops',
                       plant_args=['drop_probability:=0.1', 'rng_seed:=3'], progress=False)
    assert result.ok, result.message
    data = load_run(result.bag_path)
    # Lockstep still sends every controller-tick sample (the handshake, with the held counts after
    # a drop), so ~10 % of the 3,000 off-tick samples are missing from the recording.
    missing = 6001 - np.unique(data.encoder['sample']).size
    assert 200 < missing < 400
    summary = analyze_run(data, 0.01)
    assert summary['ground_truth']['meets_spec'] == {'settling': True, 'overshoot': True, 'sse': True}


def test_setpoint_beyond_the_travel_holds_the_cart_at_the_end_stop_within_5_volts(tmp_path):
    # The controller refuses |setpoint| > 0.387 m (issue 13); from 0.3 m, a 0.3 m step still
    # asks for 0.6 m, beyond the end stop at 0.407 m.
    result = run_graph(20.0, 1.0, 0.3, 3.0, bag=tmp_path / 'stop', progress=False,
                       plant_args=['initial_position:=0.3'])
    assert result.ok, result.message
    data = load_run(result.bag_path)
    pos = data.state['position']
    assert np.all(np.abs(pos) <= TRAVEL_HALF + 1e-12)
    assert data.state['at_end_stop'][:, -1].any()                  # reported in plant_state
    assert np.isclose(pos[-1, -1], TRAVEL_HALF, atol=1e-9) or data.state['at_end_stop'][:, 0].any()
    assert np.max(np.abs(data.command['voltage'])) == 5.0              # saturated, never beyond
    assert np.max(np.abs(data.state['voltage'])) <= 5.0


def test_two_graphs_on_one_domain_in_different_namespaces_do_not_cross_talk(tmp_path):
    """Same ROS domain, namespaces /rig_a and /rig_b: each rig only sees its own controller.

    (/clock is a global topic, so both plants' clocks meet on it; nothing computes with it.)"""
    domain = pick_domain_id()
    results = {}

    def run(name, setpoint):
        results[name] = run_graph(20.0, 1.0, setpoint, 3.0, bag=tmp_path / name, domain_id=domain,
                                  namespace=f'/{name}', progress=False)
    threads = [threading.Thread(target=run, args=('rig_a', 0.01)), threading.Thread(target=run, args=('rig_b', -0.015))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    for name, setpoint in (('rig_a', 0.01), ('rig_b', -0.015)):
        r = results[name]
        assert r.ok, f'{name}: {r.failed}: {r.message}'
        d = load_run(r.bag_path)
        assert f'/{name}/encoder' in d.samples
        assert d.samples[f'/{name}/plant_state'] == 3001               # one plant on the topic
        # One controller: a sample answered twice (re-published) has one voltage.
        volts = {}
        for k, v in zip(d.command['sample'].tolist(), d.command['voltage'].tolist()):
            assert volts.setdefault(k, v) == v
        assert np.array_equal(np.unique(d.command['sample']), np.arange(0, 3001, 2))
        y = d.encoder['counts'][-1, -1] * 2.275e-5
        assert abs(y - setpoint) < 0.1 * abs(setpoint)


def test_realtime_nodes_stop_cleanly_on_sigint_mid_run():
    """Ctrl-C lands while the nodes publish at 1 kHz / 500 Hz: exit code 0 and no traceback.
    With rclpy's signal handler (it shuts the context down from inside the handler) 6 of 36
    such stops failed: RCLError "publisher's context is invalid", RuntimeError "Unable to
    convert call argument" in a take, or a SIGSEGV destroying the node (node_main.py)."""
    env = {k: v for k, v in _env().items() if not k.startswith(('RMW_FASTRTPS', 'FASTRTPS', 'FASTDDS'))}
    for round_ in range(6):
        # Fast DDS defaults (asynchronous publication), as `ros2 run` gives them; started with the
        # stop signals held until the node takes them (as `flexcart run` does), so that on a
        # loaded machine the SIGINT cannot land in the interpreter's own start-up, before any line
        # of the node runs (that moment is test_node_signals.py's).
        controller = popen_holding_stop_signals([str(CONTROLLER_EXE), '--ros-args', '-p', 'mode:=realtime', '-p',
                                                 'wait_subscribers:=0'], env=env, stdout=subprocess.PIPE,
                                                stderr=subprocess.STDOUT, text=True)
        plant = popen_holding_stop_signals([str(PLANT_EXE), '--ros-args', '-p', 'mode:=realtime', '-p',
                                            'wait_subscribers:=1'], env=env, stdout=subprocess.PIPE,
                                           stderr=subprocess.STDOUT, text=True)
        # Mid-run: both nodes up (at load ~14 a fixed 1 s after the start landed in the imports,
        # where node_entry ends a node at once, so the stop under test was not exercised), then
        # moments from 0 to 0.5 s into the run. Their output is read meanwhile (a full pipe
        # would block a node's log write).
        lines, readers = {}, {}
        for name, proc in (('plant', plant), ('controller', controller)):
            lines[name] = []
            readers[name] = threading.Thread(target=lambda p=proc, out=lines[name]: out.extend(p.stdout), daemon=True)
            readers[name].start()
        up = {'plant': 'plant up', 'controller': 'PD up'}
        t0 = time.monotonic()
        while not all(any(up[n] in ln for ln in list(lines[n])) for n in up) and time.monotonic() - t0 < 60:
            time.sleep(0.01)
        time.sleep(0.1 * round_)
        for proc in (plant, controller):
            proc.send_signal(signal.SIGINT)
        for name, proc in (('plant', plant), ('controller', controller)):
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                # Hung on the signal: SIGABRT makes faulthandler (node_entry) print every thread's
                # Python stack into the output below; fails below (returncode -6 or -9).
                proc.send_signal(signal.SIGABRT)
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)
            readers[name].join(10)          # to the end of its output
            out = ''.join(lines[name])
            assert any(up[name] in ln for ln in lines[name]), f'{name}, round {round_}: never up:\n{out[-2000:]}'
            assert proc.returncode == 0 and 'Traceback' not in out, f'{name}, round {round_}:\n{out[-4000:]}'


def test_a_ctrl_c_during_the_safe_stop_of_a_dead_controller_keeps_the_fault_record(tmp_path):
    """The controller SIGKILLed mid-run, then Ctrl-C while the plant and the recorder run on
    (the safe-stop window, 5 s in lockstep): the run said only "flexcart: interrupted", and the
    bag had no flexcart_fault.yaml, so analyze printed no FAULT line."""
    import psutil
    import yaml
    bag = tmp_path / 'bag'
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    proc = subprocess.Popen([str(Path(__file__).resolve().parents[1] / 'tools' / 'flexcart'), 'run', '--kp', '20',
                             '--kd', '1', '--duration', '300', '--bag', str(bag)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))

    def controller_killed_mid_run():
        # the run is under way (the recorder's last flush has encoder messages): kill the
        # controller, and Ctrl-C 1 s later, within the 5 s window
        try:
            info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
            running = any(t['topic_metadata']['name'] == '/encoder' and t['message_count'] > 500
                          for t in info.get('topics_with_message_count') or ())
        except (OSError, yaml.YAMLError, KeyError, TypeError):
            return False
        controller = next((p for p in psutil.Process(proc.pid).children(recursive=True)
                           if 'pd_controller' in ' '.join(p.cmdline())), None) if running else None
        if controller is None:
            return False
        controller.kill()
        time.sleep(1.0)
        return True
    out, err = ctrl_c_when(proc, controller_killed_mid_run)
    assert proc.returncode == 130, err
    assert 'before the stop, the controller had failed: killed by SIGKILL' in err, err
    fault = yaml.safe_load((bag / 'flexcart_fault.yaml').read_text())
    assert fault['node'] == 'controller' and fault['how'] == 'killed by SIGKILL', fault
