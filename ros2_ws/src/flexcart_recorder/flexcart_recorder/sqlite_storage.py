"""The sqlite3 file of a bag: the schema of Jazzy's rosbag2_storage_sqlite3 (schema version 4),
one transaction per flush."""
from __future__ import annotations

import sqlite3
from pathlib import Path

ROS_DISTRO = 'jazzy'
METADATA_VERSION = 9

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
# Rows in timestamp order (close(resort=True), when some messages came late).
_RESORT = """
CREATE TABLE sorted(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL,
  data BLOB NOT NULL);
INSERT INTO sorted(topic_id, timestamp, data)
  SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id;
DROP TABLE messages;
ALTER TABLE sorted RENAME TO messages;
CREATE INDEX timestamp_idx ON messages (timestamp ASC);
"""


class SqliteStorage:
    """One .db3 file; what is committed is what a write error keeps."""

    extension = 'db3'

    def __init__(self, path: Path):
        self._db = sqlite3.connect(str(path))
        self._db.executescript(SQLITE_SCHEMA)
        self._db.execute('INSERT INTO schema(schema_version, ros_distro) VALUES (4, ?)', (ROS_DISTRO,))
        self._db.commit()
        self._types: set[str] = set()

    def add_topic(self, topic, qos_text: str) -> int:
        """The topic's row (and its type's definition once); the topic id."""
        if topic.msgtype not in self._types:
            self._db.execute('INSERT INTO message_definitions (topic_type, encoding, encoded_message_definition,'
                             ' type_description_hash) VALUES (?, ?, ?, ?)',
                             (topic.msgtype, 'ros2msg', topic.definition, topic.digest))
            self._types.add(topic.msgtype)
        self._db.execute('INSERT INTO topics VALUES (?, ?, ?, ?, ?, ?)',
                         (topic.id, topic.name, topic.msgtype, 'cdr', qos_text, topic.digest))
        return topic.id

    def update_qos(self, topic, qos_text: str) -> bool:
        self._db.execute('UPDATE topics SET offered_qos_profiles = ? WHERE id = ?', (qos_text, topic.id))
        return True

    def write_many(self, items) -> tuple[int, int]:
        """Write [(topic, stamp, raw), ...], count them per topic; the stamp span."""
        lo = hi = items[0][1]
        for topic, stamp, raw in items:
            self._db.execute('INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)',
                             (topic.handle, stamp, raw))
            topic.count += 1
            lo = min(lo, stamp)
            hi = max(hi, stamp)
        return lo, hi

    def flush(self) -> None:
        self._db.commit()

    def close(self, metadata_text: str, resort: bool = False) -> None:
        if resort:
            self._db.executescript(_RESORT)
            self._db.commit()
        self._db.execute('INSERT INTO metadata (metadata_version, metadata) VALUES (?, ?)',
                         (METADATA_VERSION, metadata_text))
        self._db.commit()
        self._db.close()

    def abandon(self) -> None:
        """After a write error: roll the open transaction back."""
        try:
            self._db.rollback()
        except sqlite3.Error:
            pass
        try:
            self._db.close()
        except sqlite3.Error:
            pass
