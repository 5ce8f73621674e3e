"""The node executables spin rclpy's EventsExecutor with FLEXCART_EXECUTOR=events
(node_main.make_executor; the SingleThreadedExecutor by default): what it must keep.

- Parameter services of a running executable answer under it: kp set at run time through the
  node's set_parameters service is taken (and the P law uses it: kd = 0, so the command tends to
  kp * (setpoint - position) once the bumpless offset has decayed), a value out of range is
  refused with a reason.
- rclpy 7.1.6's EventsExecutor mishandles sim-time timers, so a node with use_sim_time and a
  timer on its ROS clock falls back to the SingleThreadedExecutor (node_main.sim_time_timers);
  the project's own nodes use steady-clock timers only, also in lockstep where the controller
  runs with use_sim_time.
(Bit-identity of lockstep runs under it: tests/test_graph.py; Ctrl-C: test_node_signals.py,
test_faults.py.)
"""
import os
import signal
import subprocess
import time

import pytest
import rclpy
from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.clock import Clock, ClockType
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

from flexcart_msgs.msg import EncoderCounts, MotorCommand

from flexcart_controller.pd_node import PDControllerNode
from flexcart_runtime.node_main import make_executor, sim_time_timers
from flexcart_plant.plant_node import PlantNode
from flexcart_tools.graph.launcher import CONTROLLER_EXE, pick_domain_id

QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
SIM = Parameter('use_sim_time', Parameter.Type.BOOL, True)


def test_sim_time_timers_are_detected_and_get_the_single_threaded_executor(ros_context):
    sim = Node('sim', context=ros_context, parameter_overrides=[SIM])
    steady = Node('steady', context=ros_context, parameter_overrides=[SIM])
    plain = Node('plain', context=ros_context)
    try:
        sim.create_timer(0.01, lambda: None)
        steady.create_timer(0.01, lambda: None, clock=Clock(clock_type=ClockType.STEADY_TIME))
        plain.create_timer(0.01, lambda: None)
        assert sim_time_timers(sim)
        assert not sim_time_timers(steady)
        assert not sim_time_timers(plain)      # ROS clock without sim time: system time
        for node, single in ((sim, True), (steady, False)):
            ex = make_executor('events', node=node)
            try:
                assert isinstance(ex, SingleThreadedExecutor) == single
            finally:
                ex.shutdown()
    finally:
        for n in (sim, steady, plain):
            n.destroy_node()


def test_the_node_executables_spin_the_single_threaded_executor_unless_told_otherwise(ros_context, monkeypatch):
    # (rclpy.experimental.EventsExecutor is a factory function: the class is named by its name.)
    node = Node('plain', context=ros_context)
    try:
        for env, expected in ((None, 'SingleThreadedExecutor'), ('events', 'EventsExecutor'),
                              ('single', 'SingleThreadedExecutor')):
            if env is None:
                monkeypatch.delenv('FLEXCART_EXECUTOR', raising=False)
            else:
                monkeypatch.setenv('FLEXCART_EXECUTOR', env)
            ex = make_executor(node=node)
            try:
                assert type(ex).__name__ == expected, (env, type(ex))
            finally:
                ex.shutdown()
    finally:
        node.destroy_node()


@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
def test_project_nodes_have_no_sim_time_timers(ros_context, mode):
    # A user may run the lockstep controller with use_sim_time (it then reads /clock); in realtime
    # the controller refuses use_sim_time (its ticks follow the wall clock).
    ctl = PDControllerNode(context=ros_context, parameter_overrides=[Parameter('mode', value=mode)]
                           + ([SIM] if mode == 'lockstep' else []))
    plant = PlantNode(context=ros_context, parameter_overrides=[Parameter('mode', value=mode)])
    try:
        assert list(ctl.timers) and list(plant.timers)
        assert not sim_time_timers(ctl)
        assert not sim_time_timers(plant)
    finally:
        ctl.destroy_node()
        plant.destroy_node()


def _double(name, value):
    return ParameterMsg(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value))


def test_running_controller_executable_takes_kp_at_run_time_under_the_events_executor(ros_context):
    env = dict(os.environ, ROS_DOMAIN_ID=str(pick_domain_id()), FLEXCART_EXECUTOR='events')
    env.pop('_ROS_WHEELS_BOOTSTRAP_COMPLETE', None)
    proc = subprocess.Popen([str(CONTROLLER_EXE), '--ros-args', '-p', 'mode:=lockstep', '-p', 'kp:=20.0',
                             '-p', 'kd:=0.0', '-p', 'setpoint:=0.01', '-p', 'wait_subscribers:=1'],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    probe_ctx = rclpy.context.Context()
    rclpy.init(context=probe_ctx, domain_id=int(env['ROS_DOMAIN_ID']))
    probe = Node('probe', context=probe_ctx)
    ex = SingleThreadedExecutor(context=probe_ctx)
    ex.add_node(probe)
    commands = []
    probe.create_subscription(MotorCommand, 'motor_command', commands.append, QOS)
    pub = probe.create_publisher(EncoderCounts, 'encoder', QOS)
    client = probe.create_client(SetParameters, '/flexcart_pd_controller/set_parameters')

    def spin_until(pred, timeout=30.0):
        t0 = time.monotonic()
        while not pred() and time.monotonic() - t0 < timeout:
            ex.spin_once(timeout_sec=0.02)
        return pred()

    def answer(sample):
        msg = EncoderCounts()
        msg.sample = sample
        msg.counts = [0, 0]
        n = len(commands)
        pub.publish(msg)
        assert spin_until(lambda: len(commands) > n), f'no answer to sample {sample}'
        return commands[-1]

    def set_kp(value):
        future = client.call_async(SetParameters.Request(parameters=[_double('kp', value)]))
        assert spin_until(future.done), 'set_parameters did not answer'
        return future.result().results[0]

    try:
        assert spin_until(lambda: pub.get_subscription_count() >= 1 and client.service_is_ready()), \
            'controller not discovered'
        first = answer(0)
        assert (first.sample, first.voltage) == (0, pytest.approx(20.0 * 0.01, rel=1e-12))
        ok = set_kp(30.0)
        assert ok.successful
        refused = set_kp(5000.0)
        assert not refused.successful and 'kp' in refused.reason
        # The change is bumpless (DiscretePD.set_gains): the first command after it is the old
        # law's 20 * 0.01 V, the offset then decays with the filter pole (tau = 5 ms): after 20
        # ticks (40 ms = 8 tau) it is below 0.1 V * exp(-8) = 3.4e-5 V.
        after = [answer(k) for k in range(2, 42, 2)]
        assert [c.sample for c in after] == list(range(2, 42, 2))
        assert after[0].voltage == pytest.approx(20.0 * 0.01, abs=1e-12)
        assert after[-1].voltage == pytest.approx(30.0 * 0.01, abs=1e-4)
    finally:
        ex.shutdown()
        probe.destroy_node()
        rclpy.shutdown(context=probe_ctx)
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=20)[0]
    assert proc.returncode == 0 and 'Traceback' not in out, out[-2000:]
