"""A rosbag2 bag directory as Jazzy's rosbag2 writes it: one storage file (mcap_storage or
sqlite_storage) and metadata.yaml (version 9, `ros_distro: jazzy`, every topic's offered QoS
profiles, type hash and counts, the run's custom data), kept true to what is on disk at every
flush (`recording: incomplete` until close)."""
from __future__ import annotations

import threading
from pathlib import Path

from .mcap_storage import McapStorage
from .msgdefs import message_definition, type_hash, typestore
from .sqlite_storage import METADATA_VERSION, ROS_DISTRO, SqliteStorage

STORAGES = {'mcap': McapStorage, 'sqlite3': SqliteStorage}
DEFAULT_STORAGE = 'mcap'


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


class Topic:
    def __init__(self, tid: int, name: str, msgtype: str, definition: str, digest: str, qos: dict):
        self.id, self.name, self.msgtype, self.definition, self.digest = tid, name, msgtype, definition, digest
        self.qos = dict(qos)        # publisher gid -> offered profile (rosbag2 format)
        self.stored = list(self.qos.values())   # the profiles the storage holds (channel, topics row)
        self.count = 0              # messages written
        self.flushed = 0            # messages on disk (as of the last flush)
        self.handle = None          # storage's channel / topic id


class BagWriter:
    """A rosbag2 bag (mcap or sqlite3) written as Jazzy's rosbag2 writes it; see the module doc.

    topic() creates a topic (channel) with its definition, hash and offered QoS; write_many()
    adds messages; flush() makes what is written durable and rewrites metadata.yaml to match it;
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
        self.topics: dict[str, Topic] = {}
        self._ts = None
        self._digests: dict[str, str] = {}      # msgtype -> RIHS01 type hash
        self._types_lock = threading.Lock()
        self.written = 0
        self.min_ts = self.max_ts = None
        self.flushed_span = (None, None)
        self.closed = False
        self.bag.mkdir()
        self.fname = f'{self.bag.name}_0.{STORAGES[storage].extension}'
        self.path = self.bag / self.fname
        self._store = STORAGES[storage](self.path)
        self._write_metadata_yaml()

    # -- topics and messages
    @property
    def type_hashes(self) -> dict[str, str]:
        """The type hashes worked out so far (message type -> RIHS01 hash)."""
        with self._types_lock:
            return dict(self._digests)

    def prepare_types(self, msgtypes) -> None:
        """Load the type store and work out the type hashes of `msgtypes` now. The store is
        rosbags' Jazzy one, 0.2-0.3 s of imports here; the recorder has it done in a thread while
        discovery runs, not at the first message, where that work fell into the start of the run.
        Safe from several threads: a second caller waits for the first."""
        with self._types_lock:
            if self._ts is None:
                self._ts = typestore()
            for msgtype in msgtypes:
                if msgtype not in self._digests:
                    self._digests[msgtype] = type_hash(msgtype, self._ts)

    def topic(self, name: str, msgtype: str, qos: dict | None = None, digest: str | None = None) -> Topic:
        if name in self.topics:
            return self.topics[name]
        if digest is None:
            self.prepare_types([msgtype])      # (waits for a preparation under way)
            digest = self._digests[msgtype]
        t = Topic(len(self.topics) + 1, name, msgtype, message_definition(msgtype), digest, qos or {})
        t.handle = self._store.add_topic(t, qos_yaml(list(t.qos.values())))
        self.topics[name] = t
        return t

    def write_many(self, items) -> None:
        """Write [(topic, stamp, raw), ...] in this order (the recorder's hot path)."""
        if not items:
            return
        lo, hi = self._store.write_many(items)
        self.written += len(items)
        self.min_ts = lo if self.min_ts is None else min(self.min_ts, lo)
        self.max_ts = hi if self.max_ts is None else max(self.max_ts, hi)

    def flush(self) -> None:
        """Write out the chunk / commit; then metadata.yaml says what is on disk."""
        self._store.flush()
        for t in self.topics.values():
            t.flushed = t.count
        self.flushed_span = (self.min_ts, self.max_ts)
        self._write_metadata_yaml()

    def close(self, resort: bool = False) -> None:
        """End the bag. resort (sqlite3): rewrite the rows in timestamp order (some came late)."""
        self.flush()
        self.custom['recording'] = 'complete'
        self._store.close(yaml_dump(self.metadata()), resort=resort)
        self._write_metadata_yaml()
        self.closed = True

    def fail(self, error: BaseException) -> None:
        """After a write error: keep what the last flush put on disk, and say so in metadata.yaml."""
        self._store.abandon()
        for t in self.topics.values():
            t.count = t.flushed
        self.written = sum(t.flushed for t in self.topics.values())
        self.min_ts, self.max_ts = self.flushed_span
        self.custom['recording'] = 'incomplete'
        self.custom['write_error'] = f'{type(error).__name__}: {error}'.replace('\n', ' ')[:300]
        self._write_metadata_yaml(in_place_fallback=True)
        self.closed = True

    def update_qos(self, name: str, qos: dict) -> None:
        """Publishers seen since the topic was created. metadata.yaml's offered QoS are those the
        storage holds (readers such as rosbags match a topic's messages by them: a list that
        differs from the MCAP channel's read as no messages at all); an MCAP channel is written
        once, so the profiles of its later publishers go into custom_data (qos_of_later_publishers)."""
        t = self.topics.get(name)
        if t is not None:
            before = len(t.qos)
            for gid, profile in qos.items():
                t.qos.setdefault(gid, profile)
            if len(t.qos) != before and self._store.update_qos(t, qos_yaml(list(t.qos.values()))):
                t.stored = list(t.qos.values())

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
                                    'offered_qos_profiles': t.stored,
                                    'type_description_hash': t.digest},
                 'message_count': t.flushed} for t in self.topics.values()],
            'compression_format': '', 'compression_mode': '',
            'relative_file_paths': [self.fname],
            'files': [{'path': self.fname, 'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': duration}, 'message_count': count}],
            'custom_data': self._custom_data(), 'ros_distro': ROS_DISTRO}

    def _custom_data(self) -> dict:
        custom = dict(self.custom)
        later = {t.name: list(t.qos.values())[len(t.stored):] for t in self.topics.values()
                 if len(t.qos) > len(t.stored)}
        if later:
            custom['qos_of_later_publishers'] = yaml_dump(later)
        return custom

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
