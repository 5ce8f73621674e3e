"""The bag recorder: `python -m flexcart_tools.recorder --bag DIR [--topics ...]`.

Records the rig's topics as serialized CDR (rclpy raw subscriptions, no deserialization) into a
rosbag2 bag written with rosbags, with the flexcart message definitions registered from the
.msg files so that other rosbag2 tools can decode them.

Storage: sqlite3 (not MCAP). rosbags' MCAP writer keeps the current chunk (up to 1 MiB) in
memory and writes the chunk index, summary and footer only on close, so a SIGKILL leaves a file
rosbags cannot open. sqlite3 is transactional: the recorder commits every `--flush-interval`
seconds and rewrites metadata.yaml (atomically) right after, so after a SIGKILL the bag opens
with everything up to the last commit; a half-done transaction is rolled back, never corrupt.

Bag timestamps are the messages' header stamps (/clock: its time), not arrival times: in
lockstep they are sim time, so two identical runs record identical bags.

SIGINT/SIGTERM: stop taking new work, drain what the middleware still holds, close the bag
(final metadata.yaml). The recorder prints `recorder: ready` on stdout once subscribed, and
`recorder: matched TOPIC` when a recorded topic first has a publisher.
"""
from __future__ import annotations

import argparse
import io
import signal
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
_STAMP = struct.Struct('<iI')
CATCH_UP_BATCH = 200   # messages in one take that mean the recorder is behind: take again at once


def msg_dir() -> Path:
    """The flexcart_msgs .msg files: the installed share/ dir, else the source tree."""
    root = Path(__file__).resolve().parents[2]
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory('flexcart_msgs')) / 'msg')
    except Exception:  # no ament index in this process
        pass
    candidates += [root / 'ros2_ws' / 'install' / 'flexcart_msgs' / 'share' / 'flexcart_msgs' / 'msg',
                   root / 'ros2_ws' / 'src' / 'flexcart_msgs' / 'msg']
    for c in candidates:
        if all((c / f'{m}.msg').is_file() for m in CUSTOM_MSGS):
            return c
    raise FileNotFoundError('flexcart_msgs .msg files not found (install share/ or ros2_ws/src)')


def typestore():
    """A ROS 2 Jazzy typestore with the flexcart message types registered from their .msg files."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    d = msg_dir()
    types = {}
    for m in CUSTOM_MSGS:
        types.update(get_types_from_msg((d / f'{m}.msg').read_text(), f'flexcart_msgs/msg/{m}'))
    ts.register(types)
    return ts


def stamp_ns(raw: bytes) -> int:
    """Header stamp (ns) of a serialized message whose first field is a builtin_interfaces/Time.

    CDR: 4 bytes of encapsulation header (byte 1 = 1 little endian), then sec int32, nanosec uint32.
    """
    if raw[1] == 1:
        sec, nsec = _STAMP.unpack_from(raw, 4)
    else:
        sec, nsec = struct.unpack_from('>iI', raw, 4)
    return sec * 1_000_000_000 + nsec


def metadata_text(writer) -> str:
    """metadata.yaml for what the writer has written so far (the text rosbags writes on close)."""
    from rosbags.rosbag2.metadata import dump_qos_v9
    from ruamel.yaml import YAML
    start = writer.min_timestamp if writer.counts and sum(writer.counts.values()) else 0
    duration = max(0, writer.max_timestamp - writer.min_timestamp) if start else 0
    count = sum(writer.counts.values())
    name = writer.storage.path.name
    meta = {'rosbag2_bagfile_information': {
        'version': writer.version,
        'storage_identifier': writer.storage_plugin.name.lower(),
        'relative_file_paths': [name],
        'duration': {'nanoseconds': duration},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': [
            {'topic_metadata': {'name': c.topic, 'type': c.msgtype,
                                'serialization_format': c.ext.serialization_format,
                                'offered_qos_profiles': dump_qos_v9(c.ext.offered_qos_profiles),
                                'type_description_hash': c.digest},
             'message_count': writer.counts[c.id]} for c in writer.connections],
        'compression_format': '', 'compression_mode': '',
        'files': [{'path': name, 'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': duration}, 'message_count': count}],
        'custom_data': writer.custom_data or None,
        'ros_distro': 'rosbags',
    }}
    yaml = YAML(typ='safe')
    yaml.default_flow_style = False
    out = io.StringIO()
    yaml.dump(meta, out)
    return out.getvalue()


class BagRecorder:
    """Owns the rosbags Writer: add topics, write raw CDR, flush (commit + metadata), close."""

    def __init__(self, bag: Path, custom_data: dict[str, str] | None = None):
        from rosbags.rosbag2 import StoragePlugin, Writer
        self.ts = typestore()
        self.bag = Path(bag)
        self.writer = Writer(self.bag, version=9, storage_plugin=StoragePlugin.SQLITE3)
        for k, v in (custom_data or {}).items():
            self.writer.set_custom_data(k, str(v))
        self.writer.open()
        self.connections = {}
        self.written = 0
        self.flushed = 0

    def add_topic(self, resolved_topic: str, msgtype: str):
        conn = self.writer.add_connection(resolved_topic, msgtype, typestore=self.ts)
        self.connections[resolved_topic] = conn
        return conn

    def write(self, conn, raw: bytes) -> None:
        self.writer.write(conn, self._bag_time(stamp_ns(raw)), raw)
        self.written += 1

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

    def flush(self) -> None:
        """Commit what is written and publish a metadata.yaml that matches it."""
        if self.written == self.flushed:
            return
        self.writer.storage.conn.commit()
        meta = self.bag / 'metadata.yaml'
        tmp = meta.with_suffix('.yaml.tmp')
        tmp.write_text(metadata_text(self.writer), 'utf8')
        tmp.replace(meta)
        self.flushed = self.written

    def close(self) -> None:
        # Marks a bag closed by the recorder (the snapshots written at each flush do not say it).
        self.writer.set_custom_data('recording', 'complete')
        self.writer.close()


def _message_class(msgtype: str):
    pkg, _, name = msgtype.split('/')
    module = __import__(f'{pkg}.msg', fromlist=[name])
    return getattr(module, name)


def run(bag: Path, topics, flush_interval: float, custom_data: dict[str, str], namespace: str = '',
        poll_period: float = 0.02) -> int:
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    # Our own SIGINT/SIGTERM handling: stop, then drain and close (rclpy's handler would shut the
    # context down before the bag is complete).
    stop = {'flag': False}

    def on_signal(signum, frame):
        stop['flag'] = True
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = Node('flexcart_recorder', namespace=namespace or None)
    rec = BagRecorder(bag, custom_data)
    # KEEP_ALL reliable: the middleware holds whatever the recorder has not taken yet instead of
    # overwriting it (a keep-last reader would drop the oldest when the recorder lags).
    qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    subs = []
    for topic in topics:
        if topic not in MSG_TYPES:
            print(f'recorder: error: unknown topic {topic} (known: {", ".join(MSG_TYPES)})', file=sys.stderr)
            return 2
        msgtype = MSG_TYPES[topic]
        cls = _message_class(msgtype)
        # The callback is never run: the loop below takes the messages itself.
        sub = node.create_subscription(cls, topic, lambda raw: None, qos, raw=True)
        subs.append((sub, cls, rec.add_topic(sub.topic_name, msgtype)))
    rec.flush()

    def take_all() -> int:
        taken = 0
        for sub, cls, conn in subs:
            with sub.handle:
                while True:
                    got = sub.handle.take_message(cls, True)
                    if got is None:
                        break
                    rec.write(conn, got[0])
                    taken += 1
        return taken

    print('recorder: ready', flush=True)
    # 'recorder: matched TOPIC' once a topic has a publisher: the launcher starts the run only
    # when the controller's motor_command is matched, so a realtime bag has it from the start.
    unmatched = [sub for sub, _, _ in subs]

    def report_matches() -> None:
        for sub in list(unmatched):
            if sub.get_publisher_count() > 0:
                print(f'recorder: matched {sub.topic_name}', flush=True)
                unmatched.remove(sub)

    last_flush = time.monotonic()
    try:
        # Poll instead of waking per message: the middleware queues what arrives (keep-all) and
        # the recorder takes it in batches, ~1/poll_period wake-ups a second instead of one per
        # message (3,500 a simulated second), which leaves the CPU to the plant and controller.
        # Only a large batch (the recorder is behind) is followed by another take at once.
        while not stop['flag']:
            if unmatched:
                report_matches()
            if take_all() < CATCH_UP_BATCH:
                time.sleep(poll_period)
            if time.monotonic() - last_flush >= flush_interval:
                rec.flush()
                last_flush = time.monotonic()
        # Drain: keep taking until the middleware has nothing more for 0.2 s.
        idle_since = time.monotonic()
        while time.monotonic() - idle_since < 0.2:
            if take_all():
                idle_since = time.monotonic()
            else:
                time.sleep(0.01)
    finally:
        rec.close()
        node.destroy_node()
        rclpy.try_shutdown()
    print(f'recorder: closed {bag} ({rec.written} messages)', flush=True)
    return 0


def parse_meta(items) -> dict[str, str]:
    out = {}
    for item in items or ():
        key, sep, value = item.partition('=')
        if not sep or not key:
            raise ValueError(f'--meta expects key=value, got {item!r}')
        out[key] = value
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='python -m flexcart_tools.recorder', description=__doc__.splitlines()[0])
    parser.add_argument('--bag', required=True, help='bag directory to create (must not exist)')
    parser.add_argument('--topics', nargs='+', default=list(DEFAULT_TOPICS),
                        help=f'topics to record (default: {" ".join(DEFAULT_TOPICS)})')
    parser.add_argument('--flush-interval', type=float, default=0.5,
                        help='seconds between commits; a SIGKILL loses at most this much (default 0.5)')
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
    return run(bag, args.topics, args.flush_interval, meta, args.namespace, args.poll_period)


if __name__ == '__main__':
    sys.exit(main())
