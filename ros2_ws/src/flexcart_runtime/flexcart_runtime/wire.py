"""The rig's messages as the bytes they travel as: CDR, little endian (what rmw_fastrtps sends).

Writing: the plant publishes five messages a controller tick (two EncoderCounts, two PlantState,
one /clock) and the controller one MotorCommand. Published as message objects, each costs rclpy a
conversion from Python to C and a serialization on top of the write itself (measured: a
PlantState 31 us, 18 us of it the write); here each message is one precompiled `struct.Struct`
packed per sample, and `Publisher.publish` sends the bytes as they are (rclpy's serialized
publish). The layouts are fixed per sender (number of carts, its frame_id), so every offset and
padding byte is worked out once.

Reading: the controller's EncoderCounts and the plant's MotorCommand are taken as the bytes that
arrived (raw subscriptions) and read here (`read_encoder_counts`, `read_motor_command`): taken as
message objects they cost rclpy a conversion from C to Python of the header, its stamp and the
array (measured in one process: 34 us a take against 8 us raw). Bytes in exactly the layout
above are unpacked directly; anything else (another encapsulation, e.g. a big-endian sender,
or a length that does not fit) goes through rclpy's own deserializer, and bytes that it cannot
read either raise ValueError: the caller refuses them.

tests/test_wire.py checks every image byte for byte against rclpy.serialization.serialize_message
of the same message, and every reading against that of rclpy's deserializer, so a change to the
.msg files that is not made here fails there.
"""
from __future__ import annotations

import struct
from typing import NamedTuple

# The encapsulation header: CDR, little endian (RTPS: CDR_LE = 0x0001), options 0.
ENCAPSULATION = b'\x00\x01\x00\x00'


class _Layout:
    """A struct format built field by field, with CDR's alignment (each primitive aligned to its
    size, counted from the start of the payload, after the encapsulation header)."""

    def __init__(self):
        self.fmt = ['<4s']
        self.offset = 0

    def _align(self, n: int) -> None:
        pad = -self.offset % n
        if pad:
            self.fmt.append(f'{pad}x')
            self.offset += pad

    def add(self, code: str, count: int = 1) -> None:
        size = struct.calcsize('<' + code)
        self._align(size)
        self.fmt.append(f'{count}{code}' if count != 1 else code)
        self.offset += size * count

    def string(self, value: str) -> None:
        """A string: uint32 length with the terminating NUL, the bytes, the NUL (`s` pads with it)."""
        self.add('I')
        n = len(value.encode()) + 1
        self.fmt.append(f'{n}s')
        self.offset += n

    def sequence(self, code: str, count: int) -> None:
        self.add('I')
        if count:
            self.add(code, count)

    def compile(self) -> struct.Struct:
        return struct.Struct(''.join(self.fmt))


def _header(lay: _Layout, frame_id: str) -> None:
    lay.add('i')        # stamp.sec
    lay.add('I')        # stamp.nanosec
    lay.string(frame_id)


class EncoderCountsWire:
    """flexcart_msgs/EncoderCounts of `n_carts` carts, header.frame_id = `frame_id`."""

    def __init__(self, n_carts: int, frame_id: str):
        lay = _Layout()
        _header(lay, frame_id)
        lay.add('Q')                        # sample
        lay.sequence('i', n_carts)          # counts
        self._pack = lay.compile().pack
        self._const = (len(frame_id.encode()) + 1, frame_id.encode())
        self.n = n_carts

    def pack(self, sec: int, nanosec: int, sample: int, counts) -> bytes:
        return self._pack(ENCAPSULATION, sec, nanosec, *self._const, sample, self.n, *counts)


class PlantStateWire:
    """flexcart_msgs/PlantState of `n_carts` carts, header.frame_id empty (as the plant sends it)."""

    def __init__(self, n_carts: int):
        lay = _Layout()
        _header(lay, '')
        lay.add('Q')                        # sample
        lay.sequence('d', n_carts)          # position
        lay.sequence('d', n_carts)          # velocity
        for _ in range(4):
            lay.add('d')                    # current, voltage, power, commanded_voltage
        lay.sequence('?', n_carts)          # at_end_stop
        lay.add('?')                        # command_timed_out
        for _ in range(3):
            lay.add('I')                    # rejected, foreign, implausible commands
        lay.add('q')                        # command_sample
        lay.add('d')                        # command_age
        self._pack = lay.compile().pack
        self.n = n_carts

    def pack(self, sec, nanosec, sample, position, velocity, current, voltage, power, commanded_voltage,
             at_end_stop, command_timed_out, rejected, foreign, implausible, command_sample, command_age) -> bytes:
        n = self.n
        return self._pack(ENCAPSULATION, sec, nanosec, 1, b'', sample, n, *position, n, *velocity,
                          current, voltage, power, commanded_voltage, n, *at_end_stop, command_timed_out,
                          rejected, foreign, implausible, command_sample, command_age)


_CLOCK = struct.Struct('<4siI')


def clock(sec: int, nanosec: int) -> bytes:
    """rosgraph_msgs/Clock."""
    return _CLOCK.pack(ENCAPSULATION, sec, nanosec)


class MotorCommandWire:
    """flexcart_msgs/MotorCommand, header.frame_id = `frame_id` (the controller's source token)."""

    def __init__(self, frame_id: str):
        lay = _Layout()
        _header(lay, frame_id)
        lay.add('d')                        # voltage
        lay.add('Q')                        # sample
        self._pack = lay.compile().pack
        self._const = (len(frame_id.encode()) + 1, frame_id.encode())

    def pack(self, sec: int, nanosec: int, voltage: float, sample: int) -> bytes:
        return self._pack(ENCAPSULATION, sec, nanosec, *self._const, voltage, sample)


# ---------------------------------------------------------------- reading
class EncoderSample(NamedTuple):
    """An EncoderCounts as read off the wire."""
    sec: int
    nanosec: int
    frame_id: str
    sample: int
    counts: tuple

    @property
    def stamp_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec


class CommandSample(NamedTuple):
    """A MotorCommand as read off the wire."""
    sec: int
    nanosec: int
    frame_id: str
    voltage: float
    sample: int

    @property
    def stamp_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec


_STAMP_AND_LENGTH = struct.Struct('<iII')   # header.stamp.sec, .nanosec, frame_id's length (with NUL)
_SAMPLE_AND_COUNT = struct.Struct('<QI')    # EncoderCounts.sample, the counts' length
_VOLTAGE_AND_SAMPLE = struct.Struct('<dQ')  # MotorCommand.voltage, .sample
_COUNTS = {}                                # n -> struct.Struct of n int32


def _header_of(data: bytes):
    """(sec, nanosec, frame_id, offset after the header in `data`), or None when `data` is not a
    little-endian CDR header that fits."""
    if len(data) < 16 or data[:4] != ENCAPSULATION:
        return None
    sec, nanosec, n = _STAMP_AND_LENGTH.unpack_from(data, 4)
    end = 16 + n
    if n == 0 or len(data) < end or data[end - 1] != 0:
        return None
    try:
        frame_id = data[16:end - 1].decode()
    except UnicodeDecodeError:
        return None
    return sec, nanosec, frame_id, end + (-(end - 4) % 8)   # the next field is 8-aligned


def _deserialized(data: bytes, msg_type):
    from rclpy.serialization import deserialize_message
    try:
        return deserialize_message(data, msg_type)
    except Exception as exc:       # noqa: BLE001 - rclpy raises its own error types here
        raise ValueError(f'{len(data)} bytes that are not a {msg_type.__name__} '
                         f'({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})') from None


def read_encoder_counts(data: bytes, msg_type) -> EncoderSample:
    """The EncoderCounts in `data` (serialized); ValueError when it is none. msg_type:
    flexcart_msgs.msg.EncoderCounts, for rclpy's deserializer (this package imports no messages)."""
    head = _header_of(data)
    if head is not None:
        sec, nanosec, frame_id, at = head
        if len(data) >= at + 12:
            sample, n = _SAMPLE_AND_COUNT.unpack_from(data, at)
            if len(data) == at + 12 + 4 * n:
                counts = _COUNTS.get(n) or _COUNTS.setdefault(n, struct.Struct(f'<{n}i'))
                return EncoderSample(sec, nanosec, frame_id, sample, counts.unpack_from(data, at + 12))
    m = _deserialized(data, msg_type)
    return EncoderSample(m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, m.sample,
                         tuple(int(c) for c in m.counts))


def read_motor_command(data: bytes, msg_type) -> CommandSample:
    """The MotorCommand in `data` (serialized); ValueError when it is none. msg_type:
    flexcart_msgs.msg.MotorCommand, for rclpy's deserializer."""
    head = _header_of(data)
    if head is not None:
        sec, nanosec, frame_id, at = head
        if len(data) == at + 16:
            voltage, sample = _VOLTAGE_AND_SAMPLE.unpack_from(data, at)
            return CommandSample(sec, nanosec, frame_id, voltage, sample)
    m = _deserialized(data, msg_type)
    return CommandSample(m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, m.voltage, m.sample)
