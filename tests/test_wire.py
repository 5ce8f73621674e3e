"""The rig's wire images and readers (flexcart_runtime.wire) against rclpy's own serializer.

Independent expectation: rclpy.serialization of the same message (the generated type support, as
a node publishing message objects would send it): the same length, the same bytes wherever
rclpy's bytes are defined, and every field read back by rclpy's deserializer as it was given
(random values, so a field at a wrong offset cannot read back right). rclpy leaves alignment
padding unwritten (whatever the buffer held: seen non-zero), the images write zeros there, so
those bytes may differ, and only as zeros in the image. The readers must give every field of
what rclpy serialized, and of big-endian CDR built by hand here (which they hand to rclpy's
deserializer); bytes that are no such message must raise ValueError, never return a message.
"""
import math
import random
import struct

import pytest
from rclpy.serialization import deserialize_message, serialize_message

from flexcart_msgs.msg import EncoderCounts, MotorCommand, PlantState
from rosgraph_msgs.msg import Clock

from flexcart_runtime.wire import (EncoderCountsWire, MotorCommandWire, PlantStateWire, clock,
                                   read_encoder_counts, read_motor_command)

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


FRAME_IDS = ['', 'p', '/plant#4711-0a1b2c3d', 'abcdefg', 'ümlaut']


@pytest.mark.parametrize('frame_id', FRAME_IDS)
def test_motor_command_image_equals_rclpy_serialization(frame_id):
    wire = MotorCommandWire(frame_id)
    for i in range(40):
        sec, nsec = _stamp()
        voltage, sample = (math.nan if i == 0 else rng.uniform(-30, 30)), rng.randint(0, 2**64 - 1)
        msg = MotorCommand(voltage=voltage, sample=sample)
        msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = sec, nsec, frame_id
        raw = wire.pack(sec, nsec, voltage, sample)
        _same_image(raw, serialize_message(msg))
        back = deserialize_message(raw, MotorCommand)
        assert (back.header.stamp.sec, back.header.stamp.nanosec, back.header.frame_id) == (sec, nsec, frame_id)
        assert back.sample == sample and (back.voltage == voltage or math.isnan(voltage) and math.isnan(back.voltage))


@pytest.mark.parametrize('n_carts', [0, 1, 2, 3, 5])
@pytest.mark.parametrize('frame_id', FRAME_IDS)
def test_encoder_counts_read_gives_every_field_rclpy_serialized(n_carts, frame_id):
    for _ in range(20):
        sec, nsec = _stamp()
        sample = rng.randint(0, 2**64 - 1)
        counts = [rng.randint(-2**31, 2**31 - 1) for _ in range(n_carts)]
        msg = EncoderCounts(sample=sample, counts=counts)
        msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = sec, nsec, frame_id
        got = read_encoder_counts(serialize_message(msg), EncoderCounts)
        assert (got.sec, got.nanosec, got.frame_id, got.sample, got.counts) == (sec, nsec, frame_id, sample, tuple(counts))
        assert got.stamp_ns == sec * 1_000_000_000 + nsec


@pytest.mark.parametrize('frame_id', FRAME_IDS)
def test_motor_command_read_gives_every_field_rclpy_serialized(frame_id):
    for _ in range(40):
        sec, nsec = _stamp()
        voltage, sample = rng.uniform(-30, 30), rng.randint(0, 2**64 - 1)
        msg = MotorCommand(voltage=voltage, sample=sample)
        msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = sec, nsec, frame_id
        got = read_motor_command(serialize_message(msg), MotorCommand)
        assert (got.sec, got.nanosec, got.frame_id, got.voltage, got.sample) == (sec, nsec, frame_id, voltage, sample)


def _big_endian_header(sec, nsec, frame_id):
    """CDR_BE (encapsulation 0x0000), written by hand: the header, then its length so far."""
    text = frame_id.encode() + b'\0'
    body = struct.pack('>iII', sec, nsec, len(text)) + text
    return b'\x00\x00\x00\x00' + body + b'\0' * (-len(body) % 8)


def test_big_endian_messages_are_read_through_rclpys_deserializer():
    # A sender of the other byte order (CDR allows either; the reader follows the encapsulation).
    enc = _big_endian_header(12, 345_678_901, 'be-plant') + struct.pack('>QI2i', 77, 2, -5, 2**31 - 1)
    got = read_encoder_counts(enc, EncoderCounts)
    assert (got.sec, got.nanosec, got.frame_id, got.sample, got.counts) == (12, 345_678_901, 'be-plant', 77, (-5, 2**31 - 1))
    cmd = _big_endian_header(-3, 5, 'be-ctl') + struct.pack('>dQ', -2.5, 9)
    got = read_motor_command(cmd, MotorCommand)
    assert (got.sec, got.nanosec, got.frame_id, got.voltage, got.sample) == (-3, 5, 'be-ctl', -2.5, 9)


def test_bytes_that_are_no_message_raise_value_error():
    good_enc = EncoderCountsWire(2, 'plant').pack(1, 2, 3, [4, 5])
    good_cmd = MotorCommandWire('ctl').pack(1, 2, 0.5, 3)
    for bad in (b'', b'junk', b'\x00\x01\x00\x00', good_enc[:-4], good_enc[:10],
                good_enc[:4] + struct.pack('<iII', 0, 0, 2**31) + b'x' * 20):   # a length far past the end
        with pytest.raises(ValueError):
            read_encoder_counts(bad, EncoderCounts)
    for bad in (b'', b'junk', good_cmd[:-8], good_cmd[:4] + struct.pack('<iII', 0, 0, 10**6)):
        with pytest.raises(ValueError):
            read_motor_command(bad, MotorCommand)
