"""The plant's wire images (flexcart_plant.wire) against rclpy's own serializer.

Independent expectation: rclpy.serialization of the same message (the generated type support, as
a plant publishing message objects would send it): the same length, the same bytes wherever
rclpy's bytes are defined, and every field read back by rclpy's deserializer as it was given
(random values, so a field at a wrong offset cannot read back right). rclpy leaves alignment
padding unwritten (whatever the buffer held: seen non-zero), the images write zeros there, so
those bytes may differ, and only as zeros in the image.
"""
import math
import random

import pytest
from rclpy.serialization import deserialize_message, serialize_message

from flexcart_msgs.msg import EncoderCounts, PlantState
from rosgraph_msgs.msg import Clock

from flexcart_plant.wire import EncoderCountsWire, PlantStateWire, clock

rng = random.Random(20261223)


def _same_image(raw: bytes, ref: bytes) -> None:
    assert len(raw) == len(ref)
    differ = [i for i in range(len(raw)) if raw[i] != ref[i]]
    assert all(raw[i] == 0 for i in differ), differ


def _stamp():
    return rng.randint(-2**31, 2**31 - 1), rng.randint(0, 999_999_999)


@pytest.mark.parametrize('n_carts', [1, 2, 3, 5])
@pytest.mark.parametrize('frame_id', ['', 'p', '/plant#4711-0a1b2c3d', 'abcdefg', 'ümlaut'])
def test_encoder_counts_image_equals_rclpy_serialization(n_carts, frame_id):
    wire = EncoderCountsWire(n_carts, frame_id)
    for _ in range(20):
        sec, nsec = _stamp()
        sample = rng.randint(0, 2**64 - 1)
        counts = [rng.randint(-2**31, 2**31 - 1) for _ in range(n_carts)]
        msg = EncoderCounts(sample=sample, counts=counts)
        msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = sec, nsec, frame_id
        raw = wire.pack(sec, nsec, sample, counts)
        _same_image(raw, serialize_message(msg))
        back = deserialize_message(raw, EncoderCounts)
        assert (back.header.stamp.sec, back.header.stamp.nanosec, back.header.frame_id) == (sec, nsec, frame_id)
        assert (back.sample, back.counts.tolist()) == (sample, counts)


@pytest.mark.parametrize('n_carts', [1, 2, 3, 5])
def test_plant_state_image_equals_rclpy_serialization(n_carts):
    wire = PlantStateWire(n_carts)
    for i in range(40):
        sec, nsec = _stamp()
        f = [rng.uniform(-1e3, 1e3) for _ in range(2 * n_carts + 4)]
        stops = [rng.random() < 0.5 for _ in range(n_carts)]
        counters = [rng.randint(0, 2**32 - 1) for _ in range(3)]
        command_sample, age = (-1, math.nan) if i % 4 == 0 else (rng.randint(0, 2**63 - 1), rng.random())
        values = dict(sample=rng.randint(0, 2**64 - 1), position=f[:n_carts], velocity=f[n_carts:2 * n_carts],
                      current=f[-4], voltage=f[-3], power=f[-2], commanded_voltage=f[-1], at_end_stop=stops,
                      command_timed_out=i % 3 == 0, rejected_commands=counters[0],
                      foreign_commands=counters[1], implausible_commands=counters[2],
                      command_sample=command_sample, command_age=age)
        msg = PlantState(**values)
        msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
        raw = wire.pack(sec, nsec, *values.values())
        _same_image(raw, serialize_message(msg))
        back = deserialize_message(raw, PlantState)
        assert (back.header.stamp.sec, back.header.stamp.nanosec, back.header.frame_id) == (sec, nsec, '')
        for name, value in values.items():
            got = getattr(back, name)
            got = got.tolist() if hasattr(got, 'tolist') else list(got) if isinstance(value, list) else got
            if isinstance(value, float) and math.isnan(value):
                assert math.isnan(got), name
            else:
                assert got == value, name


def test_clock_image_equals_rclpy_serialization():
    for _ in range(50):
        sec, nsec = _stamp()
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = sec, nsec
        _same_image(clock(sec, nsec), serialize_message(msg))
        back = deserialize_message(clock(sec, nsec), Clock)
        assert (back.clock.sec, back.clock.nanosec) == (sec, nsec)
