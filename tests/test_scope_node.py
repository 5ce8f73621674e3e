"""The scope node's take (issue 12): every EncoderCounts and PlantState sample that went over the
wire reaches the scope's data in the order it came, with its values, taken raw and decoded per
batch. A publisher in this process sends messages whose values are written down here; a stand-in
for ScopeData records what the node hands it."""
import time

import pytest
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy

from flexcart_msgs.msg import EncoderCounts, PlantState

from flexcart_tools.scope.node import ScopeNode


class Recorded:
    """Stands in for ScopeData: keeps every call the node makes with a sample."""

    def __init__(self):
        self.encoders, self.states = [], []

    def on_encoder(self, sample, stamp, counts):
        self.encoders.append((sample, stamp, list(counts)))

    def on_state(self, sample, stamp, commanded, voltage, current, at_end_stop):
        self.states.append((sample, stamp, commanded, voltage, current, at_end_stop))


# (sample, stamp sec, stamp nanosec, counts): a repeat (7) and a plant restarted (back to 0),
# counts of both signs and the int32 extremes.
ENCODERS = ([(k, 1_798_000_000 + k // 1000, (k % 1000) * 1_000_000, [3 * k, -k]) for k in range(8)]
            + [(7, 1_798_000_000, 7_000_000, [21, -7]),
               (0, 1_798_000_005, 0, [2**31 - 1, -2**31]), (1, 1_798_000_005, 1_000_000, [5, 6])])
# (sample, commanded, voltage, current, at_end_stop per cart)
STATES = [(0, 0.5, 0.4921875, 0.125, [False, False]), (1, -5.0, -5.0, -1.75, [False, True]),
          (2, 1e-300, 0.0, 0.0, [True, False]), (2, 1e-300, 0.0, 0.0, [True, False]),
          (0, 2.5, 2.4990234375, 0.8125, [False, False])]


def test_the_scope_takes_every_sample_in_order_with_its_values(ros_context):
    data = Recorded()
    scope = ScopeNode(data, context=ros_context)
    plant = rclpy.create_node('flexcart_plant', context=ros_context)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    pub_e = plant.create_publisher(EncoderCounts, 'encoder', qos)
    pub_s = plant.create_publisher(PlantState, 'plant_state', qos)
    try:
        t0 = time.monotonic()
        while pub_e.get_subscription_count() < 1 or pub_s.get_subscription_count() < 1:
            assert time.monotonic() - t0 < 20, 'the scope did not subscribe'
            time.sleep(0.01)
        for sample, sec, nanosec, counts in ENCODERS:
            msg = EncoderCounts(sample=sample, counts=counts)
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
            msg.header.frame_id = 'flexcart_pd_controller:abc'   # a frame_id of the plant's kind
            pub_e.publish(msg)
        for sample, commanded, voltage, current, stops in STATES:
            msg = PlantState(sample=sample, position=[0.0, 0.001], velocity=[0.0, 0.0],
                             commanded_voltage=commanded, voltage=voltage, current=current,
                             at_end_stop=stops)
            msg.header.stamp.sec, msg.header.stamp.nanosec = 1_798_000_000, sample * 1_000_000
            pub_s.publish(msg)
        t0 = time.monotonic()
        while len(data.encoders) < len(ENCODERS) or len(data.states) < len(STATES):
            assert time.monotonic() - t0 < 20, f'taken {scope.taken} of {len(ENCODERS)}, {len(STATES)}'
            scope.take()
            time.sleep(0.01)
        scope.take()
    finally:
        plant.destroy_node()
        scope.destroy_node()

    assert [(s, c) for s, _, c in data.encoders] == [(s, c) for s, _, _, c in ENCODERS]
    for (_, stamp, _), (_, sec, nanosec, _) in zip(data.encoders, ENCODERS):
        assert stamp == pytest.approx(sec + nanosec * 1e-9, abs=1e-6)
    assert [(s, c, v, i, st) for s, _, c, v, i, st in data.states] == [
        (s, c, v, i, any(st)) for s, c, v, i, st in STATES]
    assert all(isinstance(x, (int, float, bool)) for rec in data.encoders + data.states
               for x in rec if not isinstance(x, list))   # plain Python numbers (Bokeh's JSON)
    assert scope.taken == {'encoder': len(ENCODERS), 'plant_state': len(STATES)}
