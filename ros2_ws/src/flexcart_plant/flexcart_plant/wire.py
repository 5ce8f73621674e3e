"""The plant's messages as the bytes they travel as: CDR, little endian (what rmw_fastrtps sends).

The plant publishes five messages a controller tick (two EncoderCounts, two PlantState, one
/clock). Published as message objects, each costs rclpy a conversion from Python to C and a
serialization on top of the write itself (measured: a PlantState 31 us, 18 us of it the write);
here each message is one precompiled `struct.Struct` packed per sample, and `Publisher.publish`
sends the bytes as they are (rclpy's serialized publish). The layouts are fixed per plant (number
of carts, the encoder's frame_id), so every offset and padding byte is worked out once.

tests/test_wire.py checks every image byte for byte against rclpy.serialization.serialize_message
of the same message, so a change to the .msg files that is not made here fails there.
"""
from __future__ import annotations

import struct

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
