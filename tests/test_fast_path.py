"""The nodes' fast paths: direct waits outside the executor, the realtime tick grid, the phase
tracking of the controller's ticks on the plant's sample grid.

Expected values are hand-derived (tick indices from t0 and the rate, phase shifts from the
phases fed in) or come from the offline rig simulation (`simulate --fidelity rig`), never from
the nodes themselves.
"""
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

from flexcart_msgs.msg import EncoderCounts, PlantState
from rosgraph_msgs.msg import Clock

from flexcart_controller import pd_node
from flexcart_controller.pd_node import PDControllerNode
from flexcart_runtime.direct_wait import alone_in_executor
from flexcart_core.params import load_params
from flexcart_plant.plant_node import PlantNode
from flexcart_core.simulate import simulate


def P(name, value):
    return Parameter(name, value=value)


def test_direct_path_only_for_a_node_alone_in_its_executor(ros_context):
    a, b = Node('a', context=ros_context), Node('b', context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    try:
        assert not alone_in_executor(a)            # in no executor
        executor.add_node(a)
        assert alone_in_executor(a)
        executor.add_node(b)                       # composed: they would wait for each other
        assert not alone_in_executor(a) and not alone_in_executor(b)
    finally:
        executor.shutdown()
        a.destroy_node()
        b.destroy_node()


def test_lockstep_with_direct_waits_in_both_nodes_equals_offline_rig(ros_context):
    """Plant and controller each alone in an executor of its own (both take the fast path):
    the run equals the offline rig sample for sample."""
    kp, kd, step, duration = 20.0, 1.0, 0.01, 0.3
    plant = PlantNode(context=ros_context, parameter_overrides=[P('mode', 'lockstep'), P('duration', duration),
                                                         P('wait_subscribers', 2)])
    controller = PDControllerNode(context=ros_context, parameter_overrides=[
        P('mode', 'lockstep'), P('kp', kp), P('kd', kd), P('setpoint', step)])
    probe = Node('probe', context=ros_context)     # plays the recorder: the plant waits for it
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    states = []
    probe.create_subscription(PlantState, 'plant_state', states.append, qos)
    probe.create_subscription(EncoderCounts, 'encoder', lambda m: None, qos)
    probe.create_subscription(Clock, '/clock', lambda m: None, qos)
    executors, threads = [], []
    for node in (probe, controller, plant):
        ex = SingleThreadedExecutor(context=ros_context)
        ex.add_node(node)
        executors.append(ex)
        threads.append(threading.Thread(target=ex.spin, daemon=True))
    try:
        assert alone_in_executor(plant) and alone_in_executor(controller)
        for t in threads:
            t.start()
        n = int(round(duration * 1000)) + 1
        t0 = time.monotonic()
        while (len(states) < n or not plant.finished.done()) and time.monotonic() - t0 < 60:
            time.sleep(0.01)
        assert plant.finished.done()
        sim = simulate(load_params(), kp, kd, setpoint=step, duration=duration, fidelity='rig')
        assert [s.sample for s in states] == list(range(n))
        assert np.array_equal(np.array([s.position for s in states]), sim.position)
        assert not any(s.command_timed_out for s in states[1:])
    finally:
        for ex in executors:
            ex.shutdown()
        for t in threads:
            t.join(timeout=5)
        for node in (probe, controller, plant):
            node.destroy_node()


@pytest.fixture
def realtime_controller(ros_context):
    # wait_subscribers 0: these tests call the tick grid directly, with no motor_command reader.
    node = PDControllerNode(context=ros_context, parameter_overrides=[P('mode', 'realtime'), P('rate', 500.0),
                                                                      P('wait_subscribers', 0)])
    yield node
    node.destroy_node()


def test_realtime_tick_grid_runs_the_due_tick_and_skips_late_ones(realtime_controller):
    c = realtime_controller
    c.tick_t0 = 100.0                 # tick i is due at 100 + i * 2 ms
    c._run_due_tick(100.0)            # tick 0
    c._run_due_tick(100.0015)         # tick 1 not due yet
    assert (c.commands_sent, c.ticks, c.skipped_ticks) == (1, 1, 0)
    c._run_due_tick(100.0021)         # tick 1
    c._run_due_tick(100.0023)         # nothing new: no second command for tick 1
    assert (c.commands_sent, c.ticks, c.skipped_ticks) == (2, 2, 0)
    c._run_due_tick(100.0105)         # ticks 2, 3, 4 missed: run 5 only, count 3 skipped
    assert (c.commands_sent, c.ticks, c.skipped_ticks) == (3, 6, 3)


def feed_phases(c, phases_in_plant_periods):
    """Call _track_phase with tick times whose phase on the plant's 1 ms grid is given."""
    c.latest_stamp_ns = 5_000_000_000  # newest sample stamped on the grid
    for i, ph in enumerate(phases_in_plant_periods):
        c._track_phase(c.latest_stamp_ns + int((2 * i + ph) * 1e6))


def test_phase_tracking_moves_the_tick_grid_to_half_a_plant_period_after_the_samples(realtime_controller):
    c = realtime_controller
    c.tick_t0 = 50.0
    feed_phases(c, [0.1] * (pd_node.PHASE_WINDOW - 1))
    assert c.tick_t0 == 50.0                        # not before a full window
    feed_phases(c, [0.1])
    # 0.1 of a period after the sample, wanted 0.5: the grid moves 0.4 ms later.
    assert c.tick_t0 == pytest.approx(50.0004, abs=1e-9) and c.phase_moves == 1


def test_phase_tracking_averages_on_the_circle_not_the_line(realtime_controller):
    """Ticks alternating 0.05 before and after a sample race its arrival (circular mean 0):
    move by half a period. A plain mean or median (0.5) would call that phase perfect."""
    c = realtime_controller
    c.tick_t0 = 50.0
    feed_phases(c, [0.95, 0.05] * (pd_node.PHASE_WINDOW // 2))
    assert c.tick_t0 == pytest.approx(50.0005, abs=1e-8)


def test_phase_tracking_leaves_a_phase_within_tolerance_alone(realtime_controller):
    c = realtime_controller
    c.tick_t0 = 50.0
    feed_phases(c, [0.5 + pd_node.PHASE_TOLERANCE * 0.9] * pd_node.PHASE_WINDOW)
    assert c.tick_t0 == 50.0 and c.phase_moves == 0
