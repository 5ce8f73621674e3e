"""MCAP bags (issue 11) and the recorder's share of issue 13, checked with readers that did not write them.

The recorded bags are read with the `mcap` library and decoded with `mcap-ros2-support` from the
definitions stored in the file (not with rosbags nor with flexcart's own reader), and compared
with the plant's truth: the encoder counts are floor(displacement / resolution + 1/2) of the
PlantState positions of the same sample (rig.position_to_counts, no noise by default).
"""
import errno
import json
import os
import shutil
import signal
import sqlite3
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from flexcart_tools.bags import load_run
from flexcart_tools.graph.launcher import run_graph

ROOT = Path(__file__).resolve().parents[1]
MSG_SRC = ROOT / 'ros2_ws' / 'src' / 'flexcart_msgs' / 'msg'
KP, KD, STEP, DURATION = 20.0, 1.0, 0.01, 1.5
RES = 2.275e-5
TOPICS = {'/encoder': 'flexcart_msgs/msg/EncoderCounts', '/plant_state': 'flexcart_msgs/msg/PlantState',
          '/motor_command': 'flexcart_msgs/msg/MotorCommand', '/clock': 'rosgraph_msgs/msg/Clock',
          '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}


def _env():
    return {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}


def _meta(bag):
    return yaml.safe_load((Path(bag) / 'metadata.yaml').read_text())['rosbag2_bagfile_information']


def _decode_all(path):
    """Every message of an MCAP file, decoded by mcap-ros2-support from the file's own schemas."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    out = {}
    with open(path, 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


@pytest.fixture(scope='module')
def mcap_run(tmp_path_factory):
    bag = tmp_path_factory.mktemp('mcap') / 'run'
    result = run_graph(KP, KD, STEP, DURATION, mode='lockstep', bag=bag, progress=False)
    assert result.ok, f'{result.failed}: {result.message}'
    return bag


def test_default_bag_is_mcap_and_every_message_decodes_with_the_mcap_libraries(mcap_run):
    files = sorted(p.name for p in mcap_run.iterdir())
    assert files == ['metadata.yaml', 'run_0.mcap']
    msgs = _decode_all(mcap_run / 'run_0.mcap')
    meta = _meta(mcap_run)
    counts = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
    assert {t: len(m) for t, m in msgs.items()} == counts
    assert meta['message_count'] == sum(counts.values())
    n = int(DURATION * 1000) + 1
    states = {m.sample: m for _, m in msgs['/plant_state']}
    assert sorted(states) == list(range(n)) and len(msgs['/plant_state']) == n
    x0 = np.array(states[0].position)
    for _, e in msgs['/encoder']:
        s = states[e.sample]
        truth = np.floor((np.array(s.position) - x0) / RES + 0.5).astype(np.int64)
        assert list(e.counts) == truth.tolist()
        assert (e.header.stamp.sec, e.header.stamp.nanosec) == (s.header.stamp.sec, s.header.stamp.nanosec)
    # Lockstep: one command per controller tick (every 2nd sample), each the one the plant applied
    # next (PlantState.commanded_voltage of the following sample), within the D/A range.
    cmds = {}
    for _, c in msgs['/motor_command']:
        cmds.setdefault(c.sample, c.voltage)
    assert sorted(cmds) == list(range(0, n, 2))
    for k, v in cmds.items():
        if k + 1 < n:
            assert states[k + 1].commanded_voltage == v
    assert max(abs(v) for v in cmds.values()) <= 5.0
    # The bag timestamp is the header stamp; the file is in timestamp order, but for messages the
    # recorder took too late to put in order (a machine overloaded for > 0.2 s), which it counts.
    stamps = [t for topic in msgs.values() for t, _ in topic]
    from mcap.reader import make_reader
    with open(mcap_run / 'run_0.mcap', 'rb') as f:
        order = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert len(order) == len(stamps)
    running = np.maximum.accumulate(np.array(order))
    late = int(np.count_nonzero(np.array(order[1:]) < running[:-1]))
    assert late == int(_meta(mcap_run)['custom_data'].get('out_of_stamp_order', 0))
    assert late <= 0.01 * len(order)
    for _, m in msgs['/plant_state']:
        assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec in set(order)


def test_the_recorders_message_indexes_are_mcaps_own_records_and_point_at_each_message(tmp_path):
    """The recorder writes each chunk's message indexes itself, flat (mcap_storage.FlatMessageIndex):
    the record must be byte for byte the one mcap's MessageIndex writes, and in a written bag
    every index entry must point at a Message record of its channel with its log time."""
    import struct
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader
    from flexcart_recorder.bag import BagWriter
    from flexcart_recorder.mcap_storage import FlatMessageIndex
    from flexcart_recorder.ordering import Orderer
    from flexcart_runtime.wire import EncoderCountsWire, MotorCommandWire
    pairs = [(10**18 + 7, 0), (2**63 + 5, 123456), (3, 2**40)]
    ours = FlatMessageIndex(9)
    for t, offset in pairs:
        ours.records.extend((t, offset))
    a, b = RecordBuilder(), RecordBuilder()
    ours.write(a)
    MessageIndex(channel_id=9, records=pairs).write(b)
    assert a.end() == b.end()

    writer = BagWriter(tmp_path / 'bag')
    orderer = Orderer(writer, lambda topic, wait=0.0: {})
    orderer.msgtypes = {'/encoder': 'flexcart_msgs/msg/EncoderCounts', '/motor_command': 'flexcart_msgs/msg/MotorCommand'}
    enc, cmd = EncoderCountsWire(2, 'plant'), MotorCommandWire('pd')
    sent = []
    for flush in range(2):
        orderer.begin_round()
        for ms in range(100 * flush, 100 * flush + 100):
            orderer.add(0, '/encoder', enc.pack(0, ms * 10**6, ms, [ms, -ms]), {}, 1.0)
            sent.append(('/encoder', ms * 10**6))
            if ms % 2 == 0:
                orderer.add(1, '/motor_command', cmd.pack(0, ms * 10**6, 0.25, ms), {}, 1.0)
                sent.append(('/motor_command', ms * 10**6))
        orderer.release(2.0, final=True)
        writer.flush()
    writer.close()
    channels, indexed = {}, []
    with open(next((tmp_path / 'bag').glob('*.mcap')), 'rb') as f:
        chunk = None
        for record in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if type(record).__name__ == 'Channel':
                channels[record.id] = record.topic
            elif isinstance(record, Chunk):
                chunk = record.data
            elif isinstance(record, MessageIndex) and chunk is not None:
                for log_time, offset in record.records:
                    opcode, _, channel, _, t, _ = struct.unpack_from('<BQHIQQ', chunk, offset)
                    assert opcode == 0x05 and channel == record.channel_id and t == log_time
                    indexed.append((channel, log_time))
    # (the channels as the summary section repeats them: the first ones are inside the chunks)
    assert sorted((channels[c], t) for c, t in indexed) == sorted(sent)


def _type_hashes():
    """Type hashes as the middleware reports them for live publishers (rclpy graph API)."""
    import rclpy
    from flexcart_msgs.msg import EncoderCounts, MotorCommand, PlantState
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('hash_probe', context=ctx)
    try:
        for cls, name in ((EncoderCounts, 'probe_e'), (PlantState, 'probe_s'), (MotorCommand, 'probe_c'),
                          (Clock, 'probe_k'), (DiagnosticArray, 'probe_d')):
            node.create_publisher(cls, name, 1)
        out = {}
        for name, msgtype in (('probe_e', 'EncoderCounts'), ('probe_s', 'PlantState'), ('probe_c', 'MotorCommand'),
                              ('probe_k', 'Clock'), ('probe_d', 'DiagnosticArray')):
            info = node.get_publishers_info_by_topic('/' + name)
            out[msgtype] = str(info[0].topic_type_hash)
        return out
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_mcap_bag_carries_rosbag2_jazzy_metadata(mcap_run):
    from mcap.reader import make_reader
    hashes = _type_hashes()
    with open(mcap_run / 'run_0.mcap', 'rb') as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        records = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == 'ros2'
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == set(TOPICS)
    for topic, ch in channels.items():
        schema = summary.schemas[ch.schema_id]
        assert schema.name == TOPICS[topic] and schema.encoding == 'ros2msg' and ch.message_encoding == 'cdr'
        assert ch.metadata['topic_type_hash'] == hashes[TOPICS[topic].rsplit('/', 1)[1]]
        qos = yaml.safe_load(ch.metadata['offered_qos_profiles'])
        assert qos and all(q['reliability'] == 'reliable' and q['durability'] == 'volatile' for q in qos)
        assert set(qos[0]) == {'history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan', 'liveliness',
                               'liveliness_lease_duration', 'avoid_ros_namespace_conventions'}
        if topic == '/diagnostics':   # common_interfaces' .msg text, then its dependencies
            text = schema.data.decode()
            own = (Path(sys.prefix) / 'share' / 'diagnostic_msgs' / 'msg' / 'DiagnosticArray.msg').read_text()
            assert text.startswith(own)
            assert '\n' + '=' * 80 + '\nMSG: diagnostic_msgs/DiagnosticStatus\n' in text
            assert '\n' + '=' * 80 + '\nMSG: diagnostic_msgs/KeyValue\n' in text
        elif topic != '/clock':   # the .msg text verbatim (comments kept), then its dependencies
            text = schema.data.decode()
            own = (MSG_SRC / (TOPICS[topic].rsplit('/', 1)[1] + '.msg')).read_text()
            assert text.startswith(own)
            assert '\n' + '=' * 80 + '\nMSG: std_msgs/Header\n' in text
            assert '# Two-integer timestamp' in text or 'builtin_interfaces/Time stamp' in text
    meta = yaml.safe_load(records['rosbag2']['serialized_metadata'])
    for m in (meta, _meta(mcap_run)):
        assert m['ros_distro'] == 'jazzy' and m['version'] == 9 and m['storage_identifier'] == 'mcap'
        cd = m['custom_data']
        assert cd['recording'] == 'complete' and float(cd['kp']) == KP and float(cd['kd']) == KD
        assert float(cd['setpoint']) == STEP and cd['mode'] == 'lockstep' and float(cd['encoder_resolution']) == RES
        for t in m['topics_with_message_count']:
            assert t['topic_metadata']['offered_qos_profiles']
            assert t['topic_metadata']['type_description_hash'].startswith('RIHS01_')
    assert summary.statistics.message_count == meta['message_count']


def test_the_recorder_has_its_type_hashes_before_any_message_comes(tmp_path):
    """The type hashes come from rosbags' type store, 0.2-0.3 s of imports on this machine; worked
    out at the first message, that CPU work fell into the start of the run. The recorder now works
    them out in a thread as soon as it is up: with no publisher anywhere, it has every topic's hash,
    the one the middleware reports for a live publisher, and no topic in the bag yet."""
    import rclpy
    from flexcart_recorder.bag import BagWriter
    from flexcart_recorder.msgdefs import DEFAULT_TOPICS
    from flexcart_recorder.recorder import Recorder
    hashes = _type_hashes()
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('recorder_without_publishers', context=ctx)
    writer = BagWriter(tmp_path / 'bag')
    try:
        Recorder(node, writer, DEFAULT_TOPICS)
        end = time.monotonic() + 60.0
        while len(writer.type_hashes) < len(TOPICS) and time.monotonic() < end:
            time.sleep(0.01)
        assert writer.type_hashes == {msgtype: hashes[msgtype.rsplit('/', 1)[1]] for msgtype in TOPICS.values()}
        assert writer.topics == {} and writer.written == 0
    finally:
        writer.close()
        node.destroy_node()
        rclpy.shutdown(context=ctx)


def test_flexcart_reader_agrees_with_the_mcap_libraries(mcap_run):
    d = load_run(mcap_run)
    assert d.complete and d.problems == []
    msgs = _decode_all(mcap_run / 'run_0.mcap')
    assert d.samples == {t: len(m) for t, m in msgs.items()}
    states = sorted((m.sample, m.position[-1], m.current) for _, m in msgs['/plant_state'])
    assert np.array_equal(d.state['position'][:, -1], [s[1] for s in states])
    assert np.array_equal(d.state['current'], [s[2] for s in states])


def test_sqlite3_storage_on_request_is_rosbag2_true_too(tmp_path):
    bag = tmp_path / 'db'
    result = run_graph(KP, KD, STEP, 1.0, mode='lockstep', bag=bag, progress=False, storage='sqlite3')
    assert result.ok, f'{result.failed}: {result.message}'
    assert (bag / 'db_0.db3').is_file() and not list(bag.glob('*.mcap'))
    con = sqlite3.connect(bag / 'db_0.db3')
    try:
        assert con.execute('SELECT ros_distro FROM schema').fetchall() == [('jazzy',)]
        (stored,), = con.execute('SELECT metadata FROM metadata').fetchall()
        assert yaml.safe_load(stored)['ros_distro'] == 'jazzy'
        for name, qos, digest in con.execute('SELECT name, offered_qos_profiles, type_description_hash FROM topics'):
            assert yaml.safe_load(qos) and digest.startswith('RIHS01_'), name
        defs = dict(con.execute('SELECT topic_type, encoded_message_definition FROM message_definitions'))
        assert defs['flexcart_msgs/msg/PlantState'].startswith((MSG_SRC / 'PlantState.msg').read_text())
        stamps = [t for (t,) in con.execute('SELECT timestamp FROM messages ORDER BY id')]
    finally:
        con.close()
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))
    meta = _meta(bag)
    assert meta['ros_distro'] == 'jazzy' and meta['custom_data']['recording'] == 'complete'
    d = load_run(bag)
    assert d.complete and d.samples['/plant_state'] == 1001


# ------------------------------------------------------------------------------ the recorder alone

def _recorder(bag, *extra, topics=('encoder', 'plant_state', 'motor_command')):
    proc = subprocess.Popen([sys.executable, '-m', 'flexcart_recorder.recorder', '--bag', str(bag), '--topics', *topics,
                             '--meta', 'setpoint=0.01', '--meta', 'duration=100.0', *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    assert proc.stdout.readline().strip() == 'recorder: ready'
    return proc


class _Publisher:
    """By-hand rclpy publishers in this process (as a user would write them)."""

    def __init__(self, specs):
        import rclpy
        from flexcart_msgs.msg import EncoderCounts, MotorCommand, PlantState
        self.rclpy = rclpy
        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node('by_hand', context=self.ctx)
        types = {'encoder': EncoderCounts, 'plant_state': PlantState, 'motor_command': MotorCommand}
        self.types = types
        self.pubs = [(name, self.node.create_publisher(types[name], name, qos)) for name, qos in specs]

    def wait_matched(self, timeout=15.0):
        t0 = time.monotonic()
        while any(p.get_subscription_count() < 1 for _, p in self.pubs) and time.monotonic() - t0 < timeout:
            time.sleep(0.01)

    def message(self, name, k, t_ns):
        m = self.types[name]()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(t_ns, 10**9)
        m.sample = k
        if name == 'encoder':
            m.counts = [k, -k]
        elif name == 'plant_state':
            m.position, m.velocity, m.at_end_stop = [0.0, k * 1e-6], [0.0, 0.0], [False, False]
        else:
            m.voltage = 0.001 * k
        return m

    def close(self):
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.ctx)


def test_recorder_records_by_hand_writers_of_any_qos_on_motor_command(tmp_path):
    """Issue 13: a best-effort and a reliable depth-1 publisher next to each other, every message kept."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    bag = tmp_path / 'rec'
    proc = _recorder(bag, topics=('motor_command',))
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    depth1 = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    pub = _Publisher([('motor_command', best_effort), ('motor_command', depth1)])
    try:
        # A by-hand publisher's messages reach a subscriber only once discovery matched them
        # (the plant's too): these wait for the match, as a careful script does.
        pub.wait_matched()
        n = 400
        for k in range(n):
            for j, (_, p) in enumerate(pub.pubs):
                p.publish(pub.message('motor_command', 2 * k + j, 10**9 + (2 * k + j) * 500_000))
            time.sleep(0.001)
        time.sleep(0.5)
    finally:
        pub.close()
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=20) == 0
    msgs = _decode_all(bag / 'rec_0.mcap')
    samples = sorted(m.sample for _, m in msgs['/motor_command'])
    assert samples == list(range(2 * n))        # both writers, every message, none twice
    meta = _meta(bag)
    (topic,) = meta['topics_with_message_count']
    assert sorted(q['reliability'] for q in topic['topic_metadata']['offered_qos_profiles']) == \
        ['best_effort', 'reliable']


def test_sigkilled_recorder_loses_at_most_half_a_second_and_bag_recover_writes_the_index(tmp_path):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    bag = tmp_path / 'rec'
    proc = _recorder(bag)
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pub = _Publisher([(n, qos) for n in ('encoder', 'plant_state', 'motor_command')])
    sent = []                       # (wall time, sample)
    try:
        pub.wait_matched()
        k = 0
        t_end = time.monotonic() + 2.5
        while time.monotonic() < t_end:
            for name, p in pub.pubs:
                p.publish(pub.message(name, k, 10**9 + k * 2_000_000))
            sent.append((time.monotonic(), k))
            k += 1
            time.sleep(0.002)
        t_kill = time.monotonic()
        proc.kill()                 # while the publishers still publish
        proc.wait(timeout=10)
    finally:
        pub.close()
    must_have = [s for t, s in sent if t < t_kill - 0.5]
    assert len(must_have) > 200
    d = load_run(bag)
    assert not d.complete
    assert any('no index' in p for p in d.problems) and any('did not close' in p for p in d.problems)
    got = set(d.encoder['sample'].tolist())
    assert set(must_have) <= got
    assert set(must_have) <= set(d.state['sample'].tolist()) and set(must_have) <= set(d.command['sample'].tolist())
    # metadata.yaml of the last flush matches what is in the file
    meta = _meta(bag)
    counts = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
    assert counts == d.samples and meta['custom_data']['recording'] == 'incomplete'
    out = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'analyze', str(bag)], capture_output=True, text=True,
                         timeout=120, env=_env())
    assert 'Traceback' not in out.stderr and 'no index' in out.stdout and 'bag recover' in out.stdout
    out = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'bag', 'recover', str(bag)], capture_output=True,
                         text=True, timeout=120, env=_env())
    assert out.returncode == 0, out.stderr
    from mcap.reader import make_reader
    with open(bag / 'rec_0.mcap', 'rb') as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == sum(d.samples.values())
    msgs = _decode_all(bag / 'rec_0.mcap')
    assert {t: len(m) for t, m in msgs.items()} == d.samples
    d2 = load_run(bag)
    assert not any('no index' in p for p in d2.problems) and d2.samples == d.samples
    assert _meta(bag)['custom_data']['recording'] == 'incomplete'


def _mount_tmpfs(path, size):
    path.mkdir()
    try:
        r = subprocess.run(['mount', '-t', 'tmpfs', '-o', f'size={size}', 'tmpfs', str(path)], capture_output=True,
                           timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_recorder_on_a_full_disk_writes_metadata_true_to_what_is_on_disk(tmp_path, storage):
    """Issue 13: a 1 MB tmpfs fills mid-run; metadata must say incomplete and count what is there."""
    disk = tmp_path / 'disk'
    if not _mount_tmpfs(disk, '1m'):
        pytest.skip('cannot mount a tmpfs here (needs root)')
    try:
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        bag = disk / 'rec'
        proc = _recorder(bag, '--storage', storage)
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        pub = _Publisher([(n, qos) for n in ('encoder', 'plant_state', 'motor_command')])
        try:
            pub.wait_matched()
            k = 0
            t_end = time.monotonic() + 30
            while proc.poll() is None and time.monotonic() < t_end:
                for name, p in pub.pubs:
                    p.publish(pub.message(name, k, 10**9 + k * 1_000_000))
                k += 1
                time.sleep(0.0005)
        finally:
            pub.close()
        assert proc.wait(timeout=20) == 2
        err = proc.stderr.read()
        assert 'error' in err and 'Traceback' not in err
        meta = _meta(bag)
        assert meta['custom_data']['recording'] == 'incomplete' and 'write_error' in meta['custom_data']
        counts = {t['topic_metadata']['name']: t['message_count'] for t in meta['topics_with_message_count']}
        # what is on disk, counted by readers that did not write it
        if storage == 'mcap':
            from mcap.exceptions import McapError
            from mcap.records import Channel, Message
            from mcap.stream_reader import StreamReader
            on_disk, names = {}, {}
            with open(bag / 'rec_0.mcap', 'rb') as f:
                try:
                    for rec in StreamReader(f).records:
                        if isinstance(rec, Channel):
                            names[rec.id] = rec.topic
                        elif isinstance(rec, Message):
                            on_disk[names[rec.channel_id]] = on_disk.get(names[rec.channel_id], 0) + 1
                except (McapError, EOFError):
                    pass
        else:
            con = sqlite3.connect(bag / 'rec_0.db3')
            on_disk = dict(con.execute('SELECT t.name, COUNT(*) FROM messages m JOIN topics t ON m.topic_id = t.id '
                                       'GROUP BY t.name'))
            con.close()
        assert sum(on_disk.values()) > 100
        assert counts == on_disk and meta['message_count'] == sum(on_disk.values())
        d = load_run(bag)
        assert not d.complete and any('could not write' in p for p in d.problems)
    finally:
        subprocess.run(['umount', '-l', str(disk)], capture_output=True, timeout=10)


# ------------------------------------------------------------------------------ bag info / export

def _flexcart(*args):
    return subprocess.run([str(ROOT / 'tools' / 'flexcart'), *map(str, args)], capture_output=True, text=True,
                          timeout=180, env=_env())


def test_bag_info_counts_from_the_file_with_types_qos_and_custom_data(mcap_run):
    import json
    msgs = _decode_all(mcap_run / 'run_0.mcap')
    out = _flexcart('bag', 'info', mcap_run, '--json')
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info['storage'] == 'mcap' and info['ros_distro'] == 'jazzy' and info['complete']
    assert {t['name']: t['count'] for t in info['topics']} == {t: len(m) for t, m in msgs.items()}
    assert {t['name']: t['type'] for t in info['topics']} == TOPICS
    assert all(t['offered_qos_profiles'] and t['type_hash'].startswith('RIHS01_') for t in info['topics'])
    assert info['start_ns'] == 0 and info['end_ns'] == int(DURATION * 1e9)     # lockstep: sim time
    assert info['size_bytes'] == (mcap_run / 'run_0.mcap').stat().st_size
    assert float(info['custom_data']['kp']) == KP and info['custom_data']['mode'] == 'lockstep'
    text = _flexcart('bag', 'info', mcap_run).stdout
    for needle in ('Storage id:        mcap', 'ROS Distro:        jazzy', 'Duration:          1.500000000s',
                   'Topic: /plant_state | Type: flexcart_msgs/msg/PlantState | Count: 1501', 'reliable/volatile',
                   'recording: complete'):
        assert needle in text, needle


def test_bag_export_mat_csv_parquet_hold_the_decoded_values(mcap_run, tmp_path):
    import csv

    import pyarrow.parquet as pq
    import scipy.io
    msgs = _decode_all(mcap_run / 'run_0.mcap')
    states = sorted(((m.sample, m) for _, m in msgs['/plant_state']), key=lambda x: x[0])
    pos1 = np.array([m.position[1] for _, m in states])
    current = np.array([m.current for _, m in states])
    volts = {}
    for _, c in msgs['/motor_command']:
        volts.setdefault(c.sample, c.voltage)
    for fmt in ('mat', 'csv', 'parquet'):
        out = _flexcart('bag', 'export', mcap_run, '--format', fmt, '--out', tmp_path / fmt)
        assert out.returncode == 0, out.stderr
    mat = scipy.io.loadmat(tmp_path / 'mat' / 'run.mat', squeeze_me=True, struct_as_record=False)
    st = mat['plant_state']
    assert np.array_equal(st.position_cart1_m, pos1) and np.array_equal(st.current_A, current)
    assert np.allclose(st.t_s, np.arange(len(states)) * 1e-3, atol=1e-12)
    assert float(mat['custom_data'].kp) == KP
    with open(tmp_path / 'csv' / 'plant_state.csv') as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(states)
    assert {'t_s', 'position_cart1_m', 'velocity_cart1_m_per_s', 'current_A', 'voltage_V', 'power_W'} <= set(rows[0])
    assert np.array_equal([float(r['position_cart1_m']) for r in rows], pos1)
    cmd = pq.read_table(tmp_path / 'parquet' / 'motor_command.parquet').to_pydict()
    got = dict(zip(cmd['sample'], cmd['voltage_V']))
    assert got == volts
    enc = pq.read_table(tmp_path / 'parquet' / 'encoder.parquet').to_pydict()
    assert np.allclose(enc['position_cart1_m'], np.array(enc['counts_cart1']) * RES)


def test_old_sqlite3_bags_stay_readable_by_analyze_info_and_export(tmp_path):
    """A bag as earlier versions wrote it (rosbags' sqlite3 writer, ros_distro rosbags, no QoS)."""
    import json
    from test_bags import write_bag
    bag = write_bag(tmp_path / 'old', n=60, custom={'setpoint': '0.05', 'recording': 'complete'})
    out = _flexcart('bag', 'info', bag, '--json')
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info['storage'] == 'sqlite3' and info['ros_distro'] == 'rosbags'
    assert {t['name']: t['count'] for t in info['topics']} == {'/encoder': 60, '/motor_command': 30,
                                                                '/plant_state': 60}
    assert info['start_ns'] == 5 * 10**9 and info['end_ns'] == 5 * 10**9 + 59 * 10**6
    out = _flexcart('bag', 'export', bag, '--format', 'csv', '--out', tmp_path / 'csv')
    assert out.returncode == 0, out.stderr
    enc = np.genfromtxt(tmp_path / 'csv' / 'encoder.csv', delimiter=',', names=True)
    k = np.arange(60)
    assert np.array_equal(enc['counts_cart2'], 10 * k - 2) and np.allclose(enc['t_s'], k * 1e-3)
    st = np.genfromtxt(tmp_path / 'csv' / 'plant_state.csv', delimiter=',', names=True)
    assert np.array_equal(st['position_cart1_m'], k / 1000 + 1) and np.array_equal(st['power_W'], k * 0.25)
    out = _flexcart('analyze', bag, '--json')
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)['samples'] == {'/encoder': 60, '/motor_command': 30, '/plant_state': 60}


def test_bag_commands_give_one_line_errors(tmp_path):
    for args in (('info', tmp_path / 'nope'), ('export', tmp_path / 'nope', '--format', 'csv'),
                 ('recover', tmp_path)):
        out = _flexcart('bag', *args)
        assert out.returncode == 2 and out.stderr.count('\n') == 1 and out.stderr.startswith('flexcart: error:'), out


def _first_record(data: bytes, opcode: int) -> int:
    """Byte offset of the body of the first record with `opcode` in an MCAP file's bytes."""
    pos = 8
    while pos + 9 <= len(data):
        length = struct.unpack_from('<Q', data, pos + 1)[0]
        if data[pos] == opcode:
            return pos + 9
        pos += 9 + length
    raise AssertionError(f'no record 0x{opcode:02x}')


def test_a_corrupt_mcap_file_is_refused_naming_what_is_corrupt_never_analysed(mcap_run, tmp_path):
    """One flipped byte. In a message payload it went unnoticed: the reader ignored the chunks' CRCs
    (which the writer computes), and analyze reported figures from the damaged samples. In the
    header's profile name it failed with "'utf-8' codec can't decode byte ...". Both are refused
    now, in one line: the chunk whose CRC fails, the record that does not parse."""
    original = next(mcap_run.glob('*.mcap')).read_bytes()
    chunk = _first_record(original, 0x06)
    for name, offset, reason in (
            # 50 bytes before the chunk's first message index: inside its last message
            ('payload', _first_record(original, 0x07) - 9 - 50, f'the chunk at byte {chunk - 9} fails its CRC'),
            ('header', _first_record(original, 0x01) + 4, 'the record at byte 8 does not parse')):
        bag = tmp_path / name
        shutil.copytree(mcap_run, bag)
        data = bytearray(original)
        data[offset] ^= 0xA5
        next(bag.glob('*.mcap')).write_bytes(bytes(data))
        for verb in (('analyze', bag), ('bag', 'info', bag), ('bag', 'export', bag, '--format', 'csv')):
            out = _flexcart(*verb)
            assert out.returncode == 2 and out.stderr.count('\n') == 1, (name, verb, out.stderr, out.stdout[-300:])
            assert out.stderr.startswith('flexcart: error: ') and 'is corrupt' in out.stderr, (name, verb, out.stderr)
            assert reason in out.stderr, (name, verb, out.stderr)


@pytest.mark.parametrize('compression', ['ZSTD', 'LZ4'])
def test_a_compressed_mcap_file_keeps_its_log_times_in_bag_info_and_bag_recover(mcap_run, tmp_path, compression):
    """Other tools write compressed chunks. The reader rebuilt their message records with log
    time, publish time and sequence 0: `bag info` said Duration 0 s, and `bag recover` of a cut
    file wrote every message at time 0, for good."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    from flexcart_tools.mcapio import scan
    bag = tmp_path / 'z'
    bag.mkdir()
    shutil.copy(mcap_run / 'metadata.yaml', bag / 'metadata.yaml')
    expected = {}
    with open(mcap_run / 'run_0.mcap', 'rb') as f, open(bag / 'run_0.mcap', 'wb') as g:
        reader = make_reader(f)
        w = Writer(g, compression=getattr(CompressionType, compression), chunk_size=200_000)
        w.start(profile='ros2', library='another tool')
        summary = reader.get_summary()
        sids = {i: w.register_schema(s.name, s.encoding, s.data) for i, s in summary.schemas.items()}
        cids = {i: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], dict(c.metadata))
                for i, c in summary.channels.items()}
        for _, ch, m in reader.iter_messages(log_time_order=False):
            w.add_message(cids[ch.id], log_time=m.log_time, data=m.data, publish_time=m.publish_time, sequence=m.sequence)
            expected.setdefault(ch.topic, []).append(m.log_time)
        w.finish()
    s = scan(bag / 'run_0.mcap')
    for cid, ch in s.channels.items():
        assert s.log_times(cid).tolist() == expected[ch.topic], ch.topic
    flexcart = str(ROOT / 'tools' / 'flexcart')
    info = subprocess.run([flexcart, 'bag', 'info', str(bag), '--json'], capture_output=True, text=True, timeout=60)
    first = min(t[0] for t in expected.values())
    last = max(t[-1] for t in expected.values())
    got = json.loads(info.stdout)
    assert (got['start_ns'], got['end_ns']) == (first, last), info.stdout
    size = (bag / 'run_0.mcap').stat().st_size
    with open(bag / 'run_0.mcap', 'r+b') as f:             # cut: no summary, no footer
        f.truncate(size * 3 // 4)
    subprocess.run([flexcart, 'bag', 'recover', str(bag)], capture_output=True, text=True, timeout=60, check=True)
    with open(bag / 'run_0.mcap', 'rb') as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert times and min(times) >= first and max(times) <= last


def test_bag_recover_keeps_the_whole_messages_of_a_cut_off_chunk_and_the_file_as_it_was(mcap_run, tmp_path):
    """A file cut inside a chunk: that chunk's records before the cut are whole messages, but the
    reader dropped the chunk (a file cut in its first chunk was 'empty'), and recover then
    replaced the file, so they were gone for good."""
    from mcap.reader import make_reader
    with open(mcap_run / 'run_0.mcap', 'rb') as f:
        reader = make_reader(f)
        chunks = sorted(reader.get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
        whole = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages(log_time_order=False)]
    cut_chunk = max(chunks, key=lambda c: c.chunk_length)      # a 2 s run has one large chunk
    before = sum(1 for _, t, _ in whole if t < cut_chunk.message_start_time)
    upto = sum(1 for _, t, _ in whole if t <= cut_chunk.message_end_time)
    bag = tmp_path / 'cut'
    bag.mkdir()
    shutil.copy(mcap_run / 'metadata.yaml', bag / 'metadata.yaml')
    data = (mcap_run / 'run_0.mcap').read_bytes()[:cut_chunk.chunk_start_offset + cut_chunk.chunk_length // 2]
    (bag / 'run_0.mcap').write_bytes(data)
    d = load_run(bag, need=())
    assert before < sum(d.samples.values()) < upto, (before, d.samples, upto)
    flexcart = str(ROOT / 'tools' / 'flexcart')
    out = subprocess.run([flexcart, 'bag', 'recover', str(bag)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and 'run_0.mcap.cut' in out.stdout, out.stdout + out.stderr
    assert (bag / 'run_0.mcap.cut').read_bytes() == data
    with open(bag / 'run_0.mcap', 'rb') as f:
        got = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert len(got) == sum(d.samples.values()) and set(got) <= set(whole)
    assert load_run(bag, need=()).samples == d.samples


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_publisher_that_appears_mid_run_leaves_the_bag_readable_by_rosbags(tmp_path, storage):
    """rosbags reads a topic's messages only when metadata.yaml's offered QoS equal the storage's
    (the MCAP channel, the db3 topics row). A second publisher seen after the first message went
    into metadata.yaml alone: rosbags then read no /motor_command at all."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosbags.rosbag2 import Reader
    bag = tmp_path / 'rec'
    proc = _recorder(bag, '--storage', storage, topics=('motor_command',))
    first = _Publisher([('motor_command', QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))])
    second = None
    try:
        first.wait_matched()
        for k in range(50):
            first.pubs[0][1].publish(first.message('motor_command', k, 10**9 + k * 10**6))
            time.sleep(0.002)
        time.sleep(1.5)                       # flushed, and the QoS looked up again
        second = _Publisher([('motor_command', QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))])
        second.wait_matched()
        time.sleep(1.5)
        for k in range(50, 100):
            second.pubs[0][1].publish(second.message('motor_command', k, 10**9 + k * 10**6))
            time.sleep(0.002)
        time.sleep(1.0)
    finally:
        first.close()
        if second is not None:
            second.close()
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=20) == 0
    from flexcart_recorder.msgdefs import typestore
    ts = typestore()
    with Reader(bag) as reader:
        samples = sorted(ts.deserialize_cdr(raw, c.msgtype).sample for c, _, raw in reader.messages())
    assert samples == list(range(100))
    meta = _meta(bag)
    (topic,) = meta['topics_with_message_count']
    listed = sorted(q['reliability'] for q in topic['topic_metadata']['offered_qos_profiles'])
    if storage == 'sqlite3':                  # a db3 row can be rewritten: every publisher
        assert listed == ['best_effort', 'reliable']
    else:                                     # an MCAP channel is written once: the later one is noted
        assert listed == ['reliable'] and 'best_effort' in meta['custom_data']['qos_of_later_publishers']
