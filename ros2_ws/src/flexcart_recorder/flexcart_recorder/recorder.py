"""The bag recorder: `python -m flexcart_recorder.recorder --bag DIR [--storage mcap|sqlite3] [--topics ...]`.

Records the rig's topics as serialized CDR (rclpy raw subscriptions, no deserialization) into a
rosbag2 bag, MCAP by default (Jazzy's default storage, what Foxglove/Lichtblick open), sqlite3 on
request. Both are written the way Jazzy's rosbag2 writes them: metadata.yaml version 9 with
`ros_distro: jazzy`, every topic's offered QoS profiles (from the publishers the recorder
discovered, as rosbag2's recorder takes them), the type hash (RIHS01) of every topic, the `.msg`
text verbatim as the message definition (with its dependencies, rosbag2's format), the run's
custom data; MCAP: profile `ros2`, schema encoding `ros2msg`, channel metadata
`offered_qos_profiles` and `topic_type_hash`, a `rosbag2` metadata record on close.

Crash safety (SIGKILL, power loss of the recorder): the MCAP file is chunked. Every
`--flush-interval` (0.2 s) the chunk in progress is written with its message indexes and the
file flushed, then metadata.yaml is rewritten (atomically) with the counts now on disk and
`recording: incomplete`. A SIGKILL leaves a file without its summary whose complete chunks
`flexcart analyze` reads (and says so); `flexcart bag recover BAG` writes the index. sqlite3 is
transactional: a commit at every flush. What a SIGKILL can lose: the messages still in the
ordering window (`HOLD`, 0.2 s) plus the last flush interval: under 0.5 s.

Order: bag timestamps are the messages' header stamps (/clock: its time), not arrival times, so
two identical lockstep runs record identical bags. The recorder takes in batches, topic by topic,
so arrivals are not in stamp order; it holds messages back until every active topic has passed
their stamp (at most `HOLD` s) and writes them sorted: the bag is in timestamp order.

Every writer is recorded whatever its QoS: each topic has a reliable subscription (lossless for
reliable writers: the rig's nodes). A reliable subscription never matches a best-effort writer,
which is why by-hand best-effort publishers were missing from the bags: the recorder looks at the
graph every 0.5 s and gives a topic with a best-effort writer a best-effort subscription too
(from then on that writer is matched; a careful script waits for the match before it publishes).
A message of a reliable writer then arrives on both and is written once (same source timestamp,
publication sequence number and bytes: the second is dropped).

Write failure (disk full): the recorder stops, truncates the MCAP file to its last complete flush
(sqlite3 rolls the open transaction back), writes metadata.yaml with the counts on disk and
`recording: incomplete` plus the error, and exits 2.

SIGINT/SIGTERM: stop taking new work, drain what the middleware still holds, close the bag
(final metadata.yaml, `recording: complete`). The recorder prints `recorder: ready` on stdout once
subscribed, and `recorder: matched TOPIC` when a recorded topic first has a publisher.
"""
from __future__ import annotations

import argparse
import math
import os
import re
import signal
import sqlite3
import struct
import sys
import time
from pathlib import Path

MSG_TYPES = {
    'encoder': 'flexcart_msgs/msg/EncoderCounts',
    'motor_command': 'flexcart_msgs/msg/MotorCommand',
    'plant_state': 'flexcart_msgs/msg/PlantState',
    '/clock': 'rosgraph_msgs/msg/Clock',
}
DEFAULT_TOPICS = tuple(MSG_TYPES)
CUSTOM_MSGS = ('EncoderCounts', 'MotorCommand', 'PlantState')
STORAGES = ('mcap', 'sqlite3')
DEFAULT_STORAGE = 'mcap'
ROS_DISTRO = 'jazzy'
METADATA_VERSION = 9
HOLD = 0.2              # s a message may wait for the other topics before it is written anyway
HARD_HOLD = 1.0         # s a message waits at most when the recorder is behind its queues
DEDUP_WINDOW = 2.0      # s the keys of written messages are remembered (duplicate copies)
GRAPH_PERIOD = 0.5      # s between looks for best-effort writers
_STAMP = struct.Struct('<iI')
_MESSAGE_HEADER = struct.Struct('<BQHIQQ')   # MCAP Message record: opcode, length, channel, sequence, times
CATCH_UP_BATCH = 200   # messages in one take that mean the recorder is behind: take again at once


# ------------------------------------------------------------------------------ message definitions

def msg_dir() -> Path:
    """The flexcart_msgs .msg files: the installed share/ dir, else the source tree beside this package."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory('flexcart_msgs')) / 'msg')
    except Exception:  # no ament index in this process
        pass
    candidates.append(Path(__file__).resolve().parents[2] / 'flexcart_msgs' / 'msg')   # ros2_ws/src
    for c in candidates:
        if all((c / f'{m}.msg').is_file() for m in CUSTOM_MSGS):
            return c
    raise FileNotFoundError('flexcart_msgs .msg files not found (install share/ or ros2_ws/src)')


def msg_file(package: str, name: str) -> Path:
    """The .msg file of package/msg/name: flexcart_msgs from msg_dir(), others from the ament prefixes."""
    if package == 'flexcart_msgs':
        return msg_dir() / f'{name}.msg'
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p] + [sys.prefix]
    for prefix in prefixes:
        path = Path(prefix) / 'share' / package / 'msg' / f'{name}.msg'
        if path.is_file():
            return path
    raise FileNotFoundError(f'{package}/msg/{name}.msg not found in the ament prefixes')


_PRIMITIVES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16', 'int32',
               'uint32', 'int64', 'uint64', 'string', 'wstring'}
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_TYPENAME = re.compile(r'^([a-zA-Z0-9_]+)/(?:msg/)?([a-zA-Z0-9_]+)$')


def message_definition(msgtype: str) -> str:
    """The definition text rosbag2 (Jazzy, LocalMessageDefinitionSource) stores for msgtype.

    The .msg file verbatim (comments included), then each dependency not yet given, depth first
    in sorted order, after a line of 80 '=' and `MSG: <type as written>`.
    """
    seen: set[str] = set()

    def text_of(typename: str) -> tuple[str, str]:
        m = _TYPENAME.match(typename)
        if not m:
            raise ValueError(f'message type {typename!r} not understood')
        return msg_file(m.group(1), m.group(2)).read_text(), m.group(1)

    def expand(typename: str, depth: int) -> str:
        if depth <= 0:
            raise ValueError(f'definition of {msgtype} nests too deep')
        text, package = text_of(typename)
        deps = set()
        for found in _FIELD_TYPE.finditer(text):
            t = found.group(1)
            if t in _PRIMITIVES:
                continue
            deps.add(t if '/' in t else f'{package}/{t}')
        out = text
        for dep in sorted(deps):
            if dep in seen:
                continue
            seen.add(dep)
            out += '\n' + '=' * 80 + '\n' + f'MSG: {dep}\n' + expand(dep, depth - 1)
        return out
    return expand(msgtype, 50)


def typestore():
    """A ROS 2 Jazzy typestore (rosbags) with the flexcart message types registered from their .msg files."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    d = msg_dir()
    types = {}
    for m in CUSTOM_MSGS:
        types.update(get_types_from_msg((d / f'{m}.msg').read_text(), f'flexcart_msgs/msg/{m}'))
    ts.register(types)
    return ts


def type_hash(msgtype: str, ts=None) -> str:
    """RIHS01 type hash (what `ros2 topic info -v` shows and rosbag2 stores)."""
    return (ts or typestore()).hash_rihs01(msgtype)


def stamp_ns(raw: bytes) -> int:
    """Header stamp (ns) of a serialized message whose first field is a builtin_interfaces/Time.

    CDR: 4 bytes of encapsulation header (byte 1 = 1 little endian), then sec int32, nanosec uint32.
    """
    if raw[1] == 1:
        sec, nsec = _STAMP.unpack_from(raw, 4)
    else:
        sec, nsec = struct.unpack_from('>iI', raw, 4)
    return sec * 1_000_000_000 + nsec


# ------------------------------------------------------------------------------------------ QoS

def qos_dict(profile) -> dict:
    """An rclpy QoSProfile as rosbag2 (metadata version 9) writes an offered QoS profile."""
    def t(d):
        ns = int(d.nanoseconds)
        return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}
    return {'history': profile.history.name.lower(), 'depth': int(profile.depth),
            'reliability': profile.reliability.name.lower(), 'durability': profile.durability.name.lower(),
            'deadline': t(profile.deadline), 'lifespan': t(profile.lifespan),
            'liveliness': profile.liveliness.name.lower(),
            'liveliness_lease_duration': t(profile.liveliness_lease_duration),
            'avoid_ros_namespace_conventions': bool(profile.avoid_ros_namespace_conventions)}


def yaml_dump(data) -> str:
    """Block-style YAML, keys in order; libyaml's dumper when PyYAML has it (~10x faster)."""
    import yaml
    return yaml.dump(data, Dumper=getattr(yaml, 'CSafeDumper', yaml.SafeDumper), sort_keys=False,
                     default_flow_style=False)


def qos_yaml(profiles: list[dict]) -> str:
    """The serialized form (channel metadata, sqlite3 topics table): a YAML sequence."""
    return yaml_dump(list(profiles)) if profiles else ''


# ------------------------------------------------------------------------------------------ writers

class _Topic:
    def __init__(self, tid: int, name: str, msgtype: str, definition: str, digest: str, qos: dict):
        self.id, self.name, self.msgtype, self.definition, self.digest = tid, name, msgtype, definition, digest
        self.qos = dict(qos)        # publisher gid -> offered profile (rosbag2 format)
        self.count = 0              # messages written
        self.flushed = 0            # messages on disk (as of the last flush)
        self.handle = None          # storage's channel / topic id


class _RawFile:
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


class BagWriter:
    """A rosbag2 bag (mcap or sqlite3) written as Jazzy's rosbag2 writes it; see the module doc.

    topic() creates a topic (channel) with its definition, hash and offered QoS; write() adds a
    message; flush() makes what is written durable and rewrites metadata.yaml to match it;
    close() ends the bag (`recording: complete`); fail() ends it after a write error with the
    metadata of what is on disk.
    """

    def __init__(self, bag: Path, custom_data: dict | None = None, storage: str = DEFAULT_STORAGE):
        if storage not in STORAGES:
            raise ValueError(f'unknown storage {storage!r} (mcap or sqlite3)')
        self.bag = Path(bag)
        self.storage = storage
        self.custom = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self.custom['recording'] = 'incomplete'
        self.topics: dict[str, _Topic] = {}
        self._ts = None
        self.written = 0
        self.min_ts = self.max_ts = None
        self.flushed_span = (None, None)
        self.closed = False
        self.bag.mkdir()
        self.fname = f'{self.bag.name}_0.{"mcap" if storage == "mcap" else "db3"}'
        self.path = self.bag / self.fname
        if storage == 'mcap':
            import mcap
            from mcap.writer import CompressionType, Writer
            self._file = _RawFile(self.path)
            # Chunks end at flush(), not by size (the size limit is only a backstop).
            self._mcap = Writer(self._file, chunk_size=64 * 1024 * 1024, compression=CompressionType.NONE)
            self._mcap.start(profile='ros2', library=f'flexcart recorder; mcap {getattr(mcap, "__version__", "")}')
            self._schemas: dict[str, int] = {}
            self._good = self._file.tell()
        else:
            self._db = sqlite3.connect(str(self.path))
            self._db.executescript(SQLITE_SCHEMA)
            self._db.execute('INSERT INTO schema(schema_version, ros_distro) VALUES (4, ?)', (ROS_DISTRO,))
            self._db.commit()
            self._types: set[str] = set()
        self._write_metadata_yaml()

    # -- topics and messages
    def topic(self, name: str, msgtype: str, qos: dict | None = None, digest: str | None = None) -> _Topic:
        if name in self.topics:
            return self.topics[name]
        if digest is None:
            if self._ts is None:
                self._ts = typestore()
            digest = type_hash(msgtype, self._ts)
        t = _Topic(len(self.topics) + 1, name, msgtype, message_definition(msgtype), digest, qos or {})
        if self.storage == 'mcap':
            if msgtype not in self._schemas:
                self._schemas[msgtype] = self._mcap.register_schema(msgtype, 'ros2msg', t.definition.encode())
            t.handle = self._mcap.register_channel(name, 'cdr', self._schemas[msgtype], {
                'offered_qos_profiles': qos_yaml(list(t.qos.values())), 'topic_type_hash': digest})
        else:
            if msgtype not in self._types:
                self._db.execute('INSERT INTO message_definitions (topic_type, encoding, encoded_message_definition,'
                                 ' type_description_hash) VALUES (?, ?, ?, ?)', (msgtype, 'ros2msg', t.definition, digest))
                self._types.add(msgtype)
            self._db.execute('INSERT INTO topics VALUES (?, ?, ?, ?, ?, ?)',
                             (t.id, name, msgtype, 'cdr', qos_yaml(list(t.qos.values())), digest))
            t.handle = t.id
        self.topics[name] = t
        return t

    def write_many(self, items) -> None:
        """Write [(topic, stamp, raw), ...] in this order (the recorder's hot path).

        MCAP: straight into the mcap Writer's chunk (its ChunkBuilder, message indexes and
        statistics, the same records its add_message makes, ~6x cheaper in Python; mcap is pinned).
        """
        if self.storage != 'mcap' or not items:
            for topic, stamp, raw in items:
                self.write(topic, stamp, raw)
            return
        from mcap.records import MessageIndex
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
                index = indices[cid] = MessageIndex(channel_id=cid, records=[])
            index.records.append((stamp, buf.tell()))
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
        self.written += n
        self.min_ts = lo if self.min_ts is None else min(self.min_ts, lo)
        self.max_ts = hi if self.max_ts is None else max(self.max_ts, hi)

    def write(self, topic: _Topic, stamp: int, raw: bytes) -> None:
        if self.storage == 'mcap':
            self._mcap.add_message(topic.handle, log_time=stamp, data=raw, publish_time=stamp)
        else:
            self._db.execute('INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)',
                             (topic.handle, stamp, raw))
        topic.count += 1
        self.written += 1
        self.min_ts = stamp if self.min_ts is None else min(self.min_ts, stamp)
        self.max_ts = stamp if self.max_ts is None else max(self.max_ts, stamp)

    def flush(self) -> None:
        """Write out the chunk / commit; then metadata.yaml says what is on disk."""
        if self.storage == 'mcap':
            self._mcap.flush()
            self._good = self._file.tell()
        else:
            self._db.commit()
        for t in self.topics.values():
            t.flushed = t.count
        self.flushed_span = (self.min_ts, self.max_ts)
        self._write_metadata_yaml()

    def close(self, resort: bool = False) -> None:
        """End the bag. resort (sqlite3): rewrite the rows in timestamp order (some came late)."""
        self.flush()
        if resort and self.storage == 'sqlite3':
            self._db.executescript("""
                CREATE TABLE sorted(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL,
                  data BLOB NOT NULL);
                INSERT INTO sorted(topic_id, timestamp, data)
                  SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id;
                DROP TABLE messages;
                ALTER TABLE sorted RENAME TO messages;
                CREATE INDEX timestamp_idx ON messages (timestamp ASC);
            """)
            self._db.commit()
        self.custom['recording'] = 'complete'
        meta = self.metadata()
        if self.storage == 'mcap':
            self._mcap.add_metadata('rosbag2', {'serialized_metadata': yaml_dump(meta)})
            self._mcap.finish()
            self._file.close()
        else:
            self._db.execute('INSERT INTO metadata (metadata_version, metadata) VALUES (?, ?)',
                             (METADATA_VERSION, yaml_dump(meta)))
            self._db.commit()
            self._db.close()
        self._write_metadata_yaml()
        self.closed = True

    def fail(self, error: BaseException) -> None:
        """After a write error: keep what the last flush put on disk, and say so in metadata.yaml."""
        if self.storage == 'mcap':
            try:
                self._file.truncate(self._good)   # the chunk being written is cut off: drop it
            except OSError:
                pass
            self._file.close()
        else:
            try:
                self._db.rollback()
            except sqlite3.Error:
                pass
            try:
                self._db.close()
            except sqlite3.Error:
                pass
        for t in self.topics.values():
            t.count = t.flushed
        self.written = sum(t.flushed for t in self.topics.values())
        self.min_ts, self.max_ts = self.flushed_span
        self.custom['recording'] = 'incomplete'
        self.custom['write_error'] = f'{type(error).__name__}: {error}'.replace('\n', ' ')[:300]
        self._write_metadata_yaml(in_place_fallback=True)
        self.closed = True

    def update_qos(self, name: str, qos: dict) -> None:
        """Publishers seen since the topic was created (metadata.yaml lists every one)."""
        t = self.topics.get(name)
        if t is not None:
            was_empty = not t.qos
            for gid, profile in qos.items():
                t.qos.setdefault(gid, profile)
            if was_empty and t.qos and self.storage == 'sqlite3':
                self._db.execute('UPDATE topics SET offered_qos_profiles = ? WHERE id = ?',
                                 (qos_yaml(list(t.qos.values())), t.id))

    # -- metadata
    def metadata(self) -> dict:
        """rosbag2's BagMetadata (version 9) of what is flushed."""
        start, end = self.flushed_span
        start = start or 0
        duration = (end - start) if end is not None else 0
        count = sum(t.flushed for t in self.topics.values())
        return {
            'version': METADATA_VERSION, 'storage_identifier': self.storage,
            'duration': {'nanoseconds': duration}, 'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': count,
            'topics_with_message_count': [
                {'topic_metadata': {'name': t.name, 'type': t.msgtype, 'serialization_format': 'cdr',
                                    'offered_qos_profiles': list(t.qos.values()),
                                    'type_description_hash': t.digest},
                 'message_count': t.flushed} for t in self.topics.values()],
            'compression_format': '', 'compression_mode': '',
            'relative_file_paths': [self.fname],
            'files': [{'path': self.fname, 'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': duration}, 'message_count': count}],
            'custom_data': dict(self.custom), 'ros_distro': ROS_DISTRO}

    def _write_metadata_yaml(self, in_place_fallback: bool = False) -> None:
        text = yaml_dump({'rosbag2_bagfile_information': self.metadata()})
        meta = self.bag / 'metadata.yaml'
        tmp = self.bag / '.metadata.yaml.tmp'
        try:
            tmp.write_text(text, 'utf8')
            tmp.replace(meta)
        except OSError:
            try:
                tmp.unlink()
            except OSError:
                pass
            if not in_place_fallback:
                raise
            # A full disk: rewrite in place (truncating first frees the old file's blocks).
            with open(meta, 'r+' if meta.exists() else 'w', encoding='utf8') as f:
                f.truncate(0)
                f.write(text)


SQLITE_SCHEMA = """
CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
CREATE TABLE metadata(id INTEGER PRIMARY KEY, metadata_version INTEGER NOT NULL, metadata TEXT NOT NULL);
CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
  serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL, type_description_hash TEXT NOT NULL);
CREATE TABLE message_definitions(id INTEGER PRIMARY KEY, topic_type TEXT NOT NULL, encoding TEXT NOT NULL,
  encoded_message_definition TEXT NOT NULL, type_description_hash TEXT NOT NULL);
CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL,
  data BLOB NOT NULL);
CREATE INDEX timestamp_idx ON messages (timestamp ASC);
"""


# ------------------------------------------------------------------------------------------ recording

def _message_class(msgtype: str):
    pkg, _, name = msgtype.split('/')
    module = __import__(f'{pkg}.msg', fromlist=[name])
    return getattr(module, name)


class _Orderer:
    """Holds taken messages back until every active topic has passed their stamp (at most HOLD s),
    writes each message once (a reliable writer's arrive on both subscriptions), sorted by stamp.

    A subscription is active while it received something in the last HOLD s; the watermark is
    the least of the active subscriptions' latest stamps. A message taken at least HOLD before
    the start of the last complete pass over the queues is written anyway (a stalled topic holds
    nothing up for longer; HARD_HOLD bounds the wait in any case). A message of a reliable writer taken on both subscriptions
    of a topic is written once (the second copy is dropped).
    """

    def __init__(self, writer: BagWriter, publishers):
        self.writer = writer
        self.publishers = publishers        # topic name -> {gid: qos dict} of the publishers now
        self.pending = []                   # (stamp, n, topic name, raw, key, arrival)
        self.n = 0
        self.latest = {}                    # subscription -> (latest stamp, arrival time)
        self.seen: dict[tuple, float] = {}  # keys of messages written -> when
        self.last_written = None
        self.late = 0                       # written with a stamp before one already written
        self.duplicates = 0
        self.msgtypes = {}
        self.caught_up = 0.0                # start of the last completed take of every queue
        self.dedup_topics: set[str] = set()  # topics subscribed twice (a best-effort writer)

    _last_time = 0
    SANE_AHEAD_NS = 60 * 10**9

    def _bag_time(self, t: int) -> int:
        """The bag timestamp for a header stamp: the stamp, unless it is negative or more than a
        minute ahead of the last one (a forged or broken stamp, issue 13): then the last bag time,
        so the bag's start and end stay those of the run. The payload is kept as sent."""
        if t < 0 or (self._last_time and t > self._last_time + self.SANE_AHEAD_NS):
            return self._last_time
        self._last_time = max(self._last_time, t)
        return t

    def add(self, sub: int, topic: str, raw: bytes, info: dict, now: float) -> None:
        stamp = self._bag_time(stamp_ns(raw))
        key = ((topic, info.get('source_timestamp'), info.get('publication_sequence_number'), raw)
               if topic in self.dedup_topics else None)
        self.pending.append((stamp, self.n, topic, raw, key, now))
        self.n += 1
        prev = self.latest.get(sub)
        self.latest[sub] = (max(stamp, prev[0]) if prev else stamp, now)

    def release(self, now: float, final: bool = False) -> int:
        if not self.pending:
            return 0
        self.pending.sort(key=lambda p: (p[0], p[1]))
        if final:
            cut = len(self.pending)
        else:
            active = [s for s, t in self.latest.values() if now - t < HOLD]
            watermark = min(active) if active else math.inf
            # Waited HOLD since it was taken, and the queues have been emptied since: the other
            # topics have nothing older on the way (a recorder behind its queues waits).
            horizon = max(min(now, self.caught_up) - HOLD, now - HARD_HOLD)
            old = [p[0] for p in self.pending if p[5] <= horizon]
            limit = max([watermark] + old) if old else watermark
            cut = 0
            while cut < len(self.pending) and self.pending[cut][0] <= limit:
                cut += 1
        out, self.pending = self.pending[:cut], self.pending[cut:]
        w = self.writer
        batch = []
        topics = w.topics
        last = self.last_written
        for stamp, _, topic, raw, key, _ in out:
            if key is not None:
                if key in self.seen:
                    self.duplicates += 1
                    continue
                self.seen[key] = now
            t = topics.get(topic)
            if t is None:
                t = w.topic(topic, self.msgtypes[topic], self.publishers(topic, 0.5))
            if last is not None and stamp < last:
                self.late += 1
            else:
                last = stamp
            batch.append((t, stamp, raw))
        self.last_written = last
        w.write_many(batch)
        written = len(batch)
        if self.seen and not final:
            horizon = now - DEDUP_WINDOW
            if next(iter(self.seen.values())) < horizon:
                self.seen = {k: v for k, v in self.seen.items() if v >= horizon}
        return written


def run(bag: Path, topics, flush_interval: float, custom_data: dict[str, str], namespace: str = '',
        poll_period: float = 0.02, storage: str = DEFAULT_STORAGE) -> int:
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    for topic in topics:
        if topic not in MSG_TYPES:
            print(f'recorder: error: unknown topic {topic} (known: {", ".join(MSG_TYPES)})', file=sys.stderr)
            return 2
    # Our own SIGINT/SIGTERM handling: stop, then drain and close (rclpy's handler would shut the
    # context down before the bag is complete).
    stop = {'flag': False}

    def on_signal(signum, frame):
        stop['flag'] = True
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = Node('flexcart_recorder', namespace=namespace or None)
    writer = BagWriter(bag, custom_data, storage)

    def publishers(topic: str, wait: float = 0.0) -> dict:
        """Offered QoS of the topic's publishers by gid. wait: the graph cache can lag the first
        message (it learns endpoints from another topic): look again for up to this long."""
        t_end = time.monotonic() + wait
        while True:
            try:
                infos = node.get_publishers_info_by_topic(topic)
            except Exception:  # the graph query failed: the topic is recorded without its QoS
                infos = []
            if infos or time.monotonic() >= t_end:
                return {bytes(i.endpoint_gid).hex(): qos_dict(i.qos_profile) for i in infos}
            time.sleep(0.01)

    orderer = _Orderer(writer, publishers)
    subs = []

    def subscribe(topic: str, reliability) -> tuple:
        msgtype = MSG_TYPES.get(topic) or orderer.msgtypes[topic]
        cls = _message_class(msgtype)
        # KEEP_ALL: the middleware holds what the recorder has not taken yet instead of
        # overwriting it. The callback is never run: the loop below takes the messages itself.
        qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=reliability,
                         durability=DurabilityPolicy.VOLATILE)
        sub = node.create_subscription(cls, topic, lambda raw: None, qos, raw=True)
        entry = (sub, cls, sub.topic_name, reliability == ReliabilityPolicy.RELIABLE)
        orderer.msgtypes[sub.topic_name] = msgtype
        subs.append(entry)
        return entry

    for topic in topics:
        subscribe(topic, ReliabilityPolicy.RELIABLE)
    best_effort = set()

    def look_for_best_effort_writers() -> None:
        """A best-effort writer never matches a reliable subscription: give its topic a best-effort one."""
        for sub, _, name, reliable in list(subs):
            if not reliable or name in best_effort:
                continue
            try:
                infos = node.get_publishers_info_by_topic(name)
            except Exception:  # the graph query failed: look again next time
                continue
            if any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos):
                best_effort.add(name)
                orderer.dedup_topics.add(name)
                subscribe(name, ReliabilityPolicy.BEST_EFFORT)
                print(f'recorder: best-effort writer on {name}: recording it with a best-effort subscription too',
                      flush=True)

    def take_all() -> int:
        taken = 0
        for index, (sub, cls, name, reliable) in enumerate(subs):
            now = time.monotonic()
            with sub.handle:
                while True:
                    got = sub.handle.take_message(cls, True)
                    if got is None:
                        break
                    orderer.add(index, name, got[0], got[1] if len(got) > 1 else {}, now)
                    taken += 1
        return taken

    print('recorder: ready', flush=True)
    # 'recorder: matched TOPIC' once a topic has a publisher: the launcher starts the run only
    # when the controller's motor_command is matched, so a realtime bag has it from the start.
    unmatched = {name for _, _, name, _ in subs}

    def report_matches() -> None:
        for sub, _, name, _ in list(subs):
            if name in unmatched and sub.get_publisher_count() > 0:
                print(f'recorder: matched {name}', flush=True)
                unmatched.discard(name)

    graph_checked = [0.0]

    def flush() -> None:
        now = time.monotonic()
        orderer.release(now)
        if now - graph_checked[0] >= 1.0:     # publishers that came later (metadata lists them all)
            graph_checked[0] = now
            for name in list(writer.topics):
                writer.update_qos(name, publishers(name))
        writer.flush()

    status = 0
    last_flush = last_graph = time.monotonic()
    look_for_best_effort_writers()
    try:
        try:
            # Poll instead of waking per message: the middleware queues what arrives (keep-all)
            # and the recorder takes it in batches, ~1/poll_period wake-ups a second instead of
            # one per message, which leaves the CPU to the plant and controller. Only a large
            # batch (the recorder is behind) is followed by another take at once.
            while not stop['flag']:
                if unmatched:
                    report_matches()
                if time.monotonic() - last_graph >= GRAPH_PERIOD:
                    look_for_best_effort_writers()
                    last_graph = time.monotonic()
                t_take = time.monotonic()
                n_taken = take_all()
                # Everything published before t_take has now been taken, on every topic.
                orderer.caught_up = t_take
                if n_taken < CATCH_UP_BATCH:
                    time.sleep(poll_period)
                orderer.release(time.monotonic())
                if time.monotonic() - last_flush >= flush_interval:
                    flush()
                    last_flush = time.monotonic()
            # Drain: keep taking until the middleware has nothing more for 0.2 s.
            idle_since = time.monotonic()
            while time.monotonic() - idle_since < 0.2:
                if take_all():
                    idle_since = time.monotonic()
                else:
                    time.sleep(0.01)
            orderer.release(time.monotonic(), final=True)
            for name in list(writer.topics):
                writer.update_qos(name, publishers(name))
            if orderer.late and storage == 'mcap':
                # taken more than HOLD after messages with later stamps (a starved recorder or a
                # stalled node): said, not hidden; MCAP readers order by the index's log times
                writer.custom['out_of_stamp_order'] = str(orderer.late)
            writer.close(resort=orderer.late > 0)
        except (OSError, sqlite3.Error) as exc:
            writer.fail(exc)
            print(f'recorder: error: writing {bag} failed ({type(exc).__name__}: {exc}); the bag keeps the '
                  f'{writer.written} messages of its last flush (metadata says recording: incomplete)',
                  file=sys.stderr, flush=True)
            status = 2
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if status == 0:
        extra = (f', {orderer.late} out of stamp order' if orderer.late else '')
        print(f'recorder: closed {bag} ({writer.written} messages{extra})', flush=True)
    return status


def parse_meta(items) -> dict[str, str]:
    out = {}
    for item in items or ():
        key, sep, value = item.partition('=')
        if not sep or not key:
            raise ValueError(f'--meta expects key=value, got {item!r}')
        out[key] = value
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='python -m flexcart_recorder.recorder', description=__doc__.splitlines()[0])
    parser.add_argument('--bag', required=True, help='bag directory to create (must not exist)')
    parser.add_argument('--storage', choices=STORAGES, default=DEFAULT_STORAGE,
                        help=f'rosbag2 storage (default {DEFAULT_STORAGE})')
    parser.add_argument('--topics', nargs='+', default=list(DEFAULT_TOPICS),
                        help=f'topics to record (default: {" ".join(DEFAULT_TOPICS)})')
    parser.add_argument('--flush-interval', type=float, default=0.2,
                        help='seconds between flushes; a SIGKILL loses at most this much plus the '
                             f'{HOLD:g} s ordering window (default 0.2)')
    parser.add_argument('--meta', action='append', metavar='KEY=VALUE',
                        help='run description stored in the bag metadata custom_data')
    parser.add_argument('--poll-period', type=float, default=0.02,
                        help='seconds between takes when little is queued (default 0.02)')
    parser.add_argument('--namespace', default='', help='namespace of the rig (relative topics resolve in it)')
    args = parser.parse_args(argv)
    bag = Path(args.bag)
    if bag.exists():
        print(f'recorder: error: {bag} exists already, not overwriting', file=sys.stderr)
        return 2
    if not bag.parent.is_dir():
        print(f'recorder: error: parent directory {bag.parent} does not exist', file=sys.stderr)
        return 2
    if not args.flush_interval > 0:
        print('recorder: error: --flush-interval must be > 0', file=sys.stderr)
        return 2
    try:
        meta = parse_meta(args.meta)
    except ValueError as exc:
        print(f'recorder: error: {exc}', file=sys.stderr)
        return 2
    return run(bag, args.topics, args.flush_interval, meta, args.namespace, args.poll_period, args.storage)


if __name__ == '__main__':
    sys.exit(main())
