"""The MCAP file of a bag: profile `ros2`, schema encoding `ros2msg`, channel metadata
`offered_qos_profiles` and `topic_type_hash`, chunks ended at every flush, the `rosbag2`
metadata record on close (as Jazzy's rosbag2_storage_mcap writes it)."""
from __future__ import annotations

import os
import struct
import sys
from array import array
from pathlib import Path

from mcap.records import MessageIndex

_MESSAGE_HEADER = struct.Struct('<BQHIQQ')   # MCAP Message record: opcode, length, channel, sequence, times
_MESSAGE_INDEX_HEADER = struct.Struct('<BQHI')  # MCAP MessageIndex record: opcode, length, channel, records' bytes
_OPCODE_MESSAGE_INDEX = 0x07


class FlatMessageIndex(MessageIndex):
    """A chunk's message index of one channel, its (log time, offset) pairs kept flat in an array
    of uint64 and written as one block: the same record mcap's MessageIndex writes, which packs
    two integers per call (its writes were ~3 % of a recorded composed run)."""

    def __init__(self, channel_id: int):
        super().__init__(channel_id=channel_id, records=array('Q'))

    def write(self, stream) -> None:
        flat = self.records
        if sys.byteorder != 'little':
            flat = array('Q', flat)
            flat.byteswap()
        stream.write(_MESSAGE_INDEX_HEADER.pack(_OPCODE_MESSAGE_INDEX, 6 + 8 * len(flat), self.channel_id,
                                                8 * len(flat)))
        stream.write(flat.tobytes())


class RawFile:
    """An unbuffered file for the MCAP writer: what `write` returned is in the file (or an OSError)."""

    def __init__(self, path: Path):
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.pos = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view.nbytes:
            n = os.write(self.fd, view)
            self.pos += n
            view = view[n:]
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def truncate(self, size: int) -> None:
        os.ftruncate(self.fd, size)
        os.lseek(self.fd, size, os.SEEK_SET)
        self.pos = size

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class McapStorage:
    """One MCAP file; `good` is the file's length at the last flush (what a write error keeps)."""

    extension = 'mcap'

    def __init__(self, path: Path):
        import mcap
        from mcap.writer import CompressionType, Writer
        self._file = RawFile(path)
        # Chunks end at flush(), not by size (the size limit is only a backstop).
        self._mcap = Writer(self._file, chunk_size=64 * 1024 * 1024, compression=CompressionType.NONE)
        self._mcap.start(profile='ros2', library=f'flexcart recorder; mcap {getattr(mcap, "__version__", "")}')
        self._schemas: dict[str, int] = {}
        self.good = self._file.tell()

    def add_topic(self, topic, qos_text: str) -> int:
        """Register the topic's channel (and its type's schema once); the channel id."""
        if topic.msgtype not in self._schemas:
            self._schemas[topic.msgtype] = self._mcap.register_schema(topic.msgtype, 'ros2msg',
                                                                      topic.definition.encode())
        return self._mcap.register_channel(topic.name, 'cdr', self._schemas[topic.msgtype], {
            'offered_qos_profiles': qos_text, 'topic_type_hash': topic.digest})

    def update_qos(self, topic, qos_text: str) -> bool:
        """A channel's metadata is written once: False, the publishers seen later are not in it."""
        return False

    def write_many(self, items) -> tuple[int, int]:
        """Write [(topic, stamp, raw), ...] in this order, count them per topic; the stamp span.

        Straight into the mcap Writer's chunk (its ChunkBuilder, message indexes and statistics,
        the same records its add_message makes, ~6x cheaper in Python; mcap is pinned): the
        recorder's hot path.
        """
        w = self._mcap
        cb = w._Writer__chunk_builder
        stats = w._Writer__statistics
        buf = cb.record_writer._buffer
        indices = cb.message_indices
        counts = stats.channel_message_counts
        pack = _MESSAGE_HEADER.pack
        lo = hi = items[0][1]
        for topic, stamp, raw in items:
            cid = topic.handle
            index = indices.get(cid)
            if index is None:
                index = indices[cid] = FlatMessageIndex(cid)
            records = index.records
            records.append(stamp)
            records.append(buf.tell())
            buf.write(pack(0x05, 22 + len(raw), cid, 0, stamp, stamp))
            buf.write(raw)
            counts[cid] += 1
            topic.count += 1
            lo = stamp if stamp < lo else lo
            hi = stamp if stamp > hi else hi
        n = len(items)
        cb.message_start_time = lo if cb.num_messages == 0 else min(cb.message_start_time, lo)
        cb.message_end_time = max(cb.message_end_time, hi)
        cb.num_messages += n
        stats.message_start_time = lo if stats.message_count == 0 else min(stats.message_start_time, lo)
        stats.message_end_time = max(stats.message_end_time, hi)
        stats.message_count += n
        return lo, hi

    def flush(self) -> None:
        """End the chunk in progress (with its message indexes) and write it out."""
        self._mcap.flush()
        self.good = self._file.tell()

    def close(self, metadata_text: str, resort: bool = False) -> None:
        """The `rosbag2` metadata record, the summary; the file is complete. (MCAP readers order
        by the index's log times: messages out of stamp order need no rewrite.)"""
        self._mcap.add_metadata('rosbag2', {'serialized_metadata': metadata_text})
        self._mcap.finish()
        self._file.close()

    def abandon(self) -> None:
        """After a write error: cut the chunk being written off, keep what the last flush wrote."""
        try:
            self._file.truncate(self.good)
        except OSError:
            pass
        self._file.close()
