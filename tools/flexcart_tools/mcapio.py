"""Fast reading of MCAP files as the recorder writes them (uncompressed chunks), complete or cut short.

The top-level records are walked once (a few per chunk: the chunk and its message indexes); the
messages of a channel are then gathered from the memory-mapped file with numpy, without a
Python step per message. A file whose end is missing (the recorder was killed or its disk was
full: no summary, maybe half a chunk) is read up to its last complete chunk. Compressed chunks
(other writers) fall back to the `mcap` library's stream reader. Pure Python/numpy (no rclpy).
"""
from __future__ import annotations

import mmap
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

MAGIC = b'\x89MCAP0\r\n'
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 1, 2, 3, 4, 5, 6, 7
OP_METADATA, OP_DATA_END = 0x0C, 0x0F
MESSAGE_HEADER = 2 + 4 + 8 + 8          # channel id, sequence, log time, publish time


class McapFormatError(ValueError):
    """Not an MCAP file, or a record that does not parse."""


@dataclass
class Channel:
    id: int
    topic: str
    schema_id: int
    message_encoding: str
    metadata: dict


@dataclass
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class McapScan:
    """What an MCAP file holds. offsets: channel id -> absolute file offsets of its message records."""
    path: Path
    buf: np.ndarray
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    offsets: dict = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)   # metadata records by name
    chunks: int = 0
    complete: bool = False        # data end and summary present (closed by its writer)
    data_end: int = 0             # bytes of the file that parse (the rest is a cut-off record)
    salvaged: int = 0             # messages read from a cut-off chunk (its whole records)
    salvaged_end: int = 0         # where that chunk's last whole record ends (0: none)
    size: int = 0
    compressed: bool = False
    profile: str = ''
    library: str = ''

    def count(self, channel_id: int) -> int:
        return int(sum(len(a) for a in self.offsets.get(channel_id, [])))

    def all_offsets(self, channel_id: int) -> np.ndarray:
        parts = self.offsets.get(channel_id, [])
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def matrix(self, channel_id: int):
        """(n, size) uint8 array of the channel's message data when all have one size, else a list of bytes."""
        offs = self.all_offsets(channel_id)
        if not offs.size:
            return []
        lengths = self._u64_at(offs + 1) - MESSAGE_HEADER
        data = offs + 9 + MESSAGE_HEADER
        if np.all(lengths == lengths[0]):
            L = int(lengths[0])
            if L == 0:
                return [b''] * offs.size
            windows = np.lib.stride_tricks.sliding_window_view(self.buf, L)
            return windows[data]
        return [self.buf[o:o + n].tobytes() for o, n in zip(data.tolist(), lengths.tolist())]

    def messages(self, channel_id: int) -> list[bytes]:
        m = self.matrix(channel_id)
        return [bytes(r) for r in m] if isinstance(m, np.ndarray) else m

    def log_times(self, channel_id: int) -> np.ndarray:
        offs = self.all_offsets(channel_id)
        return self._u64_at(offs + 9 + 6).astype(np.int64) if offs.size else np.zeros(0, np.int64)

    def _u64_at(self, offs: np.ndarray) -> np.ndarray:
        idx = offs[:, None] + np.arange(8)[None, :]
        return self.buf[idx].copy().view('<u8')[:, 0]


def _str(b, p: int) -> tuple[str, int]:
    n = struct.unpack_from('<I', b, p)[0]
    return bytes(b[p + 4:p + 4 + n]).decode('utf8'), p + 4 + n


def _map(b, p: int) -> tuple[dict, int]:
    n = struct.unpack_from('<I', b, p)[0]
    end, p, out = p + 4 + n, p + 4, {}
    while p < end:
        k, p = _str(b, p)
        v, p = _str(b, p)
        out[k] = v
    return out, end


def _parse_schema(b, p: int) -> Schema:
    sid = struct.unpack_from('<H', b, p)[0]
    name, p = _str(b, p + 2)
    enc, p = _str(b, p)
    n = struct.unpack_from('<I', b, p)[0]
    return Schema(sid, name, enc, bytes(b[p + 4:p + 4 + n]))


def _parse_channel(b, p: int) -> Channel:
    cid, sid = struct.unpack_from('<HH', b, p)
    topic, p = _str(b, p + 4)
    enc, p = _str(b, p)
    meta, p = _map(b, p)
    return Channel(cid, topic, sid, enc, meta)


def scan(path) -> McapScan:
    """Walk an MCAP file (see the module doc). Raises McapFormatError when it is not MCAP at all,
    or is corrupt: a record that does not parse, an uncompressed chunk that fails its CRC."""
    path = Path(path)
    size = path.stat().st_size
    if size < len(MAGIC):
        raise McapFormatError(f'{path.name} is not an MCAP file ({size} bytes)')
    with open(path, 'rb') as f:
        mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    b = mm
    if b[:8] != MAGIC:
        raise McapFormatError(f'{path.name} is not an MCAP file (no magic)')
    s = McapScan(path, np.frombuffer(mm, dtype=np.uint8), size=size)
    pos = 8
    chunk = None                 # (records start, records end, channel ids indexed)
    chunks = []                  # every chunk's (records start, records end, compression)
    try:
        while pos + 9 <= size:
            op = b[pos]
            length = struct.unpack_from('<Q', b, pos + 1)[0]
            body = pos + 9
            if body + length > size:  # a record cut off by the end of the file
                if op == OP_CHUNK:
                    _salvage_chunk(s, b, body)
                break
            if op == OP_HEADER:
                s.profile, p = _str(b, body)
                s.library, _ = _str(b, p)
            elif _definition(s, b, op, body):
                pass
            elif op == OP_CHUNK:
                if chunk is not None:
                    _finish_chunk(s, chunk)
                p = body + 8 + 8 + 8 + 4
                comp, p = _str(b, p)
                rec_len = struct.unpack_from('<Q', b, p)[0]
                start = p + 8
                if comp:
                    s.compressed = True
                else:
                    _check_crc(path, mm, pos, start, rec_len, struct.unpack_from('<I', b, body + 24)[0])
                chunk = [start, start + rec_len, set(), comp]
                chunks.append((start, start + rec_len, comp))
                s.chunks += 1
            elif op == OP_MESSAGE_INDEX and chunk is not None:
                cid = struct.unpack_from('<H', b, body)[0]
                n = struct.unpack_from('<I', b, body + 2)[0]
                if not chunk[3]:
                    pairs = np.frombuffer(mm, dtype='<u8', count=n // 8, offset=body + 6).reshape(-1, 2)
                    s.offsets.setdefault(cid, []).append(pairs[:, 1].astype(np.int64) + chunk[0])
                chunk[2].add(cid)
            elif op == OP_MESSAGE:
                cid = struct.unpack_from('<H', b, body)[0]
                s.offsets.setdefault(cid, []).append(np.array([pos], np.int64))
            elif op == OP_METADATA:
                name, p = _str(b, body)
                s.metadata[name], _ = _map(b, p)
            elif op == OP_DATA_END:
                if chunk is not None:
                    _finish_chunk(s, chunk)
                    chunk = None
                s.data_end = body + length
                s.complete = size >= s.data_end + 9 + 20 + 8 and b[size - 8:size] == MAGIC
                break
            pos = body + length
            s.data_end = pos
    except (UnicodeDecodeError, struct.error) as exc:
        raise McapFormatError(f'{path.name} is corrupt: the record at byte {pos} does not parse '
                              f'({type(exc).__name__})') from None
    if chunk is not None:
        _finish_chunk(s, chunk, last=True)
    if any(cid not in s.channels for cid in s.offsets):
        _find_channels(s, chunks)
    if s.compressed:
        _read_compressed(s)
    return s


def _salvage_chunk(s: McapScan, b, body: int) -> None:
    """The whole records of an uncompressed chunk cut off by the end of the file (a recorder
    killed while writing it): its messages are complete up to the cut, only the CRC and the
    indexes are missing. A 2 s run is one chunk: without this, such a file read as empty."""
    p = body + 8 + 8 + 8 + 4
    if p + 4 > s.size:
        return
    comp, p = _str(b, p)
    if comp or p + 8 > s.size:
        return
    start = p + 8
    raw = memoryview(s.buf)
    end = start
    for op, rec_body in _records(raw, start, s.size):
        end = rec_body + struct.unpack_from('<Q', raw, rec_body - 8)[0]
        if _definition(s, raw, op, rec_body, replace=False):
            continue
        if op == OP_MESSAGE:
            cid = struct.unpack_from('<H', raw, rec_body)[0]
            s.offsets.setdefault(cid, []).append(np.array([rec_body - 9], np.int64))
            s.salvaged += 1
    s.salvaged_end = end


def _check_crc(path: Path, mm, pos: int, start: int, length: int, crc: int) -> None:
    """An uncompressed chunk's records against the CRC-32 its writer put in its header (0: none
    computed). A flipped byte in a payload parses as well as the right one: only this catches it."""
    if crc and zlib.crc32(memoryview(mm)[start:start + length]) != crc:
        raise McapFormatError(f'{path.name} is corrupt: the chunk at byte {pos} fails its CRC')


def _records(b, pos: int, end: int):
    """(opcode, body offset) of each whole record in b[pos:end]."""
    while pos + 9 <= end:
        length = struct.unpack_from('<Q', b, pos + 1)[0]
        if pos + 9 + length > end:
            return
        yield b[pos], pos + 9
        pos += 9 + length


def _find_channels(s: McapScan, chunks) -> None:
    """Channels whose messages were found but whose records were not: a writer may register a
    channel in a chunk that holds none of its messages (rosbag2 registers a topic when it is
    created). From the summary section when the file has one, else from every chunk's records."""
    raw = memoryview(s.buf)
    if s.complete:
        _definitions(s, raw, s.data_end, s.size)
    for start, end, comp in chunks:
        if comp or all(cid in s.channels for cid in s.offsets):
            continue
        _definitions(s, raw, start, end)


def _definition(s: McapScan, raw, op: int, body: int, replace: bool = True) -> bool:
    """A schema or channel record at `body` into `s` (replace=False: only if its id is new);
    False for a record of another kind."""
    if op == OP_SCHEMA:
        sc = _parse_schema(raw, body)
        table, key, value = s.schemas, sc.id, sc
    elif op == OP_CHANNEL:
        ch = _parse_channel(raw, body)
        table, key, value = s.channels, ch.id, ch
    else:
        return False
    if replace or key not in table:
        table[key] = value
    return True


def _definitions(s: McapScan, raw, pos: int, end: int) -> None:
    """The schema and channel records in raw[pos:end] not known yet (up to a footer)."""
    for op, body in _records(raw, pos, end):
        if op == OP_FOOTER:
            return
        _definition(s, raw, op, body, replace=False)


def _finish_chunk(s: McapScan, chunk, last: bool = False) -> None:
    """Channels and schemas inside a chunk; the messages of a chunk whose index is not (all) on disk.

    Walked record by record only when needed: the chunk names a channel not known yet, or it is
    the last one of a file cut short (its message indexes may be missing).
    """
    start, end, indexed, comp = chunk
    if comp or not (last or not indexed or any(c not in s.channels for c in indexed)):
        return
    raw = memoryview(s.buf)
    for op, body in _records(raw, start, end):
        if _definition(s, raw, op, body):
            continue
        if op == OP_MESSAGE:
            cid = struct.unpack_from('<H', raw, body)[0]
            if cid not in indexed:
                s.offsets.setdefault(cid, []).append(np.array([body - 9], np.int64))   # the record's start


def _read_compressed(s: McapScan) -> None:
    """Compressed chunks (not the recorder's): decode with the mcap library into an in-memory copy."""
    from mcap.exceptions import McapError
    from mcap.records import Channel as RChannel, Message, Schema as RSchema
    from mcap.stream_reader import StreamReader
    datas: dict[int, list] = {}          # channel -> its Message records
    with open(s.path, 'rb') as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, RSchema):
                    s.schemas[rec.id] = Schema(rec.id, rec.name, rec.encoding, rec.data)
                elif isinstance(rec, RChannel):
                    s.channels[rec.id] = Channel(rec.id, rec.topic, rec.schema_id, rec.message_encoding,
                                                 dict(rec.metadata))
                elif isinstance(rec, Message):
                    datas.setdefault(rec.channel_id, []).append(rec)
        except (McapError, EOFError, struct.error, ValueError):
            pass
    # Rebuild a buffer of plain message records so that matrix() works the same way.
    parts, offsets, pos = [], {}, 0
    for cid, msgs in datas.items():
        offs = []
        for m in msgs:           # the record as it was: sequence, log and publish time with the data
            d = m.data
            rec = (bytes([OP_MESSAGE]) + struct.pack('<QHIQQ', MESSAGE_HEADER + len(d), cid, m.sequence,
                                                     m.log_time, m.publish_time) + d)
            offs.append(pos)
            parts.append(rec)
            pos += len(rec)
        offsets[cid] = [np.array(offs, np.int64)]
    s.buf = np.frombuffer(b''.join(parts), dtype=np.uint8) if parts else np.zeros(0, np.uint8)
    s.offsets = offsets
