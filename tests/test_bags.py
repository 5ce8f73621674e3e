"""Bags: the vectorized decoder against known messages, bad bags, the recorder on SIGINT/SIGKILL."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from flexcart_tools.bags import BagError, load_run
from flexcart_recorder.msgdefs import typestore

ROOT = Path(__file__).resolve().parents[1]
ENC, CMD, ST = ('flexcart_msgs/msg/EncoderCounts', 'flexcart_msgs/msg/MotorCommand',
                'flexcart_msgs/msg/PlantState')


def _header(ts, t_ns, frame_id):
    Time = ts.types['builtin_interfaces/msg/Time']
    Header = ts.types['std_msgs/msg/Header']
    return Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=frame_id)


def write_bag(path, n=50, n_carts=3, frame_id='rig7', topics=(ENC, CMD, ST), custom=None, t0_ns=5 * 10**9,
              drop_command=None):
    """A bag with known values: counts[k, i] = 10 k - i, position[k, i] = k / 1000 + i, etc."""
    ts = typestore()
    E, C, S = (ts.types[t] for t in (ENC, CMD, ST))
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        for k, v in (custom or {}).items():
            w.set_custom_data(k, v)
        conns = {t: w.add_connection('/' + {ENC: 'encoder', CMD: 'motor_command', ST: 'plant_state'}[t], t,
                                     typestore=ts) for t in topics}
        for k in range(n):
            t_ns = t0_ns + k * 10**6
            h = _header(ts, t_ns, frame_id)
            if ENC in conns:
                m = E(header=h, sample=k, counts=np.array([10 * k - i for i in range(n_carts)], dtype=np.int32))
                w.write(conns[ENC], t_ns, ts.serialize_cdr(m, ENC))
            if ST in conns:
                m = S(header=h, sample=k, position=np.array([k / 1000 + i for i in range(n_carts)]),
                      velocity=np.array([-k / 7.0 - i for i in range(n_carts)]), current=k / 3.0, voltage=-k / 9.0,
                      power=k * 0.25, commanded_voltage=k * 1.5,
                      at_end_stop=np.array([(k + i) % 3 == 0 for i in range(n_carts)], dtype=bool),
                      command_timed_out=(k % 4 == 1), rejected_commands=k // 5,
                          foreign_commands=k // 7, implausible_commands=k // 11, command_sample=k - 1,
                          command_age=k * 1e-4)
                w.write(conns[ST], t_ns, ts.serialize_cdr(m, ST))
            if CMD in conns and k % 2 == 0 and k != drop_command:
                m = C(header=h, voltage=k / 11.0, sample=k)
                w.write(conns[CMD], t_ns, ts.serialize_cdr(m, CMD))
    return path


def test_round_trip_decodes_every_field_of_every_message(tmp_path):
    bag = write_bag(tmp_path / 'b', custom={'setpoint': '0.01', 'recording': 'complete'})
    d = load_run(bag)
    k = np.arange(50)
    assert d.samples == {'/encoder': 50, '/motor_command': 25, '/plant_state': 50}
    assert d.complete and d.meta['setpoint'] == '0.01'
    assert np.array_equal(d.encoder['sample'], k)
    assert np.array_equal(d.encoder['counts'], 10 * k[:, None] - np.arange(3)[None, :])
    assert np.allclose(d.encoder['t'], k * 1e-3, rtol=0, atol=1e-12)
    st = d.state
    assert np.array_equal(st['position'], k[:, None] / 1000 + np.arange(3)[None, :])
    assert np.array_equal(st['velocity'], -k[:, None] / 7.0 - np.arange(3)[None, :])
    assert np.array_equal(st['current'], k / 3.0) and np.array_equal(st['voltage'], -k / 9.0)
    assert np.array_equal(st['power'], k * 0.25) and np.array_equal(st['commanded_voltage'], k * 1.5)
    assert np.array_equal(st['at_end_stop'], (k[:, None] + np.arange(3)[None, :]) % 3 == 0)
    assert np.array_equal(st['timed_out'], k % 4 == 1) and np.array_equal(st['rejected'], k // 5)
    assert np.array_equal(st['foreign'], k // 7) and np.array_equal(st['implausible'], k // 11)
    assert np.array_equal(st['command_sample'], k - 1) and np.array_equal(st['command_age'], k * 1e-4)
    assert np.array_equal(d.command['sample'], k[::2]) and np.array_equal(d.command['voltage'], k[::2] / 11.0)


def test_round_trip_with_empty_frame_id_and_two_carts(tmp_path):
    d = load_run(write_bag(tmp_path / 'b', n=7, n_carts=2, frame_id=''))
    assert np.array_equal(d.encoder['counts'][:, 1], 10 * np.arange(7) - 1)
    assert np.array_equal(d.state['position'][:, 1], np.arange(7) / 1000 + 1)


def test_missing_bag_directory_is_a_one_line_error(tmp_path):
    with pytest.raises(BagError, match='does not exist'):
        load_run(tmp_path / 'nope')


def test_directory_without_metadata_is_not_a_bag(tmp_path):
    (tmp_path / 'b').mkdir()
    with pytest.raises(BagError, match='no metadata.yaml'):
        load_run(tmp_path / 'b')


def test_bag_without_messages_is_empty(tmp_path):
    bag = write_bag(tmp_path / 'b', n=0)
    with pytest.raises(BagError, match='empty'):
        load_run(bag)


def test_bag_without_plant_state_names_the_missing_topic(tmp_path):
    bag = write_bag(tmp_path / 'b', topics=(ENC, CMD))
    with pytest.raises(BagError, match='no plant_state'):
        load_run(bag)


def test_truncated_database_is_a_one_line_error_from_the_cli(tmp_path):
    bag = write_bag(tmp_path / 'b', n=3000, custom={'setpoint': '0.01'})
    db = bag / 'b.db3'
    size = db.stat().st_size
    with open(db, 'r+b') as f:
        f.truncate(size // 3)
    with pytest.raises(BagError):
        load_run(bag)
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'analyze', str(bag)], capture_output=True,
                          text=True, timeout=60, env=env)
    assert proc.returncode == 2
    assert proc.stderr.count('\n') == 1 and proc.stderr.startswith('flexcart: error: bag')


def _publish_for(seconds, period=0.002):
    """Publish EncoderCounts/PlantState/MotorCommand from this process; returns messages sent."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from flexcart_msgs.msg import EncoderCounts, MotorCommand, PlantState
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bag_test_publisher', context=ctx)
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pubs = [node.create_publisher(t, n, qos) for t, n in
            ((EncoderCounts, 'encoder'), (PlantState, 'plant_state'), (MotorCommand, 'motor_command'))]
    t0 = time.monotonic()
    while any(p.get_subscription_count() < 1 for p in pubs):
        assert time.monotonic() - t0 < 20, 'recorder did not subscribe'
        time.sleep(0.01)
    sent = 0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        e = EncoderCounts(sample=sent, counts=[sent, -sent])
        e.header.stamp.sec, e.header.stamp.nanosec = divmod(sent * 10**6, 10**9)
        s = PlantState(sample=sent, position=[0.0, sent * 1e-6], velocity=[0.0, 0.0], at_end_stop=[False, False])
        s.header.stamp = e.header.stamp
        c = MotorCommand(sample=sent, voltage=0.5)
        c.header.stamp = e.header.stamp
        for p, m in zip(pubs, (e, s, c)):
            p.publish(m)
        sent += 1
        time.sleep(period)
    for p in pubs:
        p.wait_for_all_acked(rclpy.duration.Duration(seconds=2.0))
    node.destroy_node()
    rclpy.shutdown(context=ctx)
    return sent


def _start_recorder(bag, *extra):
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    proc = subprocess.Popen([sys.executable, '-m', 'flexcart_recorder.recorder', '--bag', str(bag), *extra,
                             '--topics', 'encoder', 'plant_state', 'motor_command', '--flush-interval', '0.2',
                             '--meta', 'setpoint=0.01', '--meta', 'duration=100.0'],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    assert proc.stdout.readline().strip() == 'recorder: ready'
    return proc


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_recorder_stopped_by_signal_leaves_a_complete_bag_with_every_message(tmp_path, sig):
    bag = tmp_path / 'rec'
    proc = _start_recorder(bag)
    sent = _publish_for(1.0)
    proc.send_signal(sig)
    assert proc.wait(timeout=20) == 0
    # Each recorded topic is reported once it has a publisher (the launcher waits for
    # motor_command's before it starts the run).
    out = proc.stdout.read()
    for topic in ('/encoder', '/plant_state', '/motor_command'):
        assert out.count(f'recorder: matched {topic}\n') == 1, out
    d = load_run(bag)
    assert d.complete
    assert d.samples == {'/encoder': sent, '/plant_state': sent, '/motor_command': sent}
    assert np.array_equal(d.encoder['counts'][:, 0], np.arange(sent))


def test_recorder_killed_keeps_everything_up_to_the_last_flush_and_analyze_says_so(tmp_path):
    bag = tmp_path / 'rec'
    proc = _start_recorder(bag)
    sent = _publish_for(1.5)
    time.sleep(0.5)          # > 2 flush intervals: everything sent is committed
    proc.kill()
    proc.wait(timeout=10)
    d = load_run(bag)
    assert not d.complete
    assert d.samples['/encoder'] == sent
    assert any('did not close' in p for p in d.problems)
    assert any('ends at' in p for p in d.problems)          # the run was to last 100 s
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    out = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'analyze', str(bag)], capture_output=True, text=True,
                         timeout=60, env=env)
    assert 'Traceback' not in out.stderr
    assert 'did not close' in out.stdout


def _recorder_pid(bag: Path, timeout: float = 60.0) -> int:
    """The pid of the recorder process writing `bag` (found by its command line)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        for entry in Path('/proc').iterdir():
            if not entry.name.isdigit():
                continue
            try:
                argv = (entry / 'cmdline').read_bytes().split(b'\0')
            except OSError:
                continue
            if b'flexcart_recorder.recorder' in argv and str(bag).encode() in argv:
                return int(entry.name)
        time.sleep(0.02)
    raise AssertionError(f'no recorder process for {bag}')


def _lockstep_run_with_its_recorder_stopped(tmp_path, duration: float, stopped_s: float):
    """A recorded lockstep run whose recorder is SIGSTOPped for `stopped_s` once data flows (the
    first flush has reached the file: the plant has started); (RunResult, bag path)."""
    from flexcart_tools.graph.launcher import run_graph
    import threading

    bag = tmp_path / 'bag'
    result = {}
    runner = threading.Thread(target=lambda: result.update(
        r=run_graph(20.0, 1.0, 0.01, duration, mode='lockstep', bag=bag, progress=False, log_dir=tmp_path / 'logs')))
    runner.start()
    pid = None
    try:
        pid = _recorder_pid(bag)
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and sum(f.stat().st_size for f in bag.glob('*.mcap')) < 50_000:
            time.sleep(0.02)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(stopped_s)
    finally:
        if pid is not None:
            os.kill(pid, signal.SIGCONT)
        runner.join()
    return result['r'], bag


def test_a_recorder_stalled_for_seconds_in_a_lockstep_run_loses_no_sample(tmp_path):
    """A lockstep run's recorder that stands still (SIGSTOP, as a starved process does) for 2 s
    while the plant goes on at several thousand samples a second: its bag still holds every sample
    of every topic, in order.

    The multi-graph test once lost plant_state samples 529-786 of a lockstep run: with two graphs
    on two cores the recorder fell behind, datagrams overflowed its socket buffer, and the plant's
    keep-last-1000 writers had dropped those samples before the repair asked for them. In lockstep
    the plant's and the controller's writers now keep every sample a reliable reader has not
    acknowledged (keep-all): a reader that stalls slows the run down instead of losing its data.
    """
    r, bag = _lockstep_run_with_its_recorder_stopped(tmp_path, 20.0, 2.0)
    assert r.ok, r.message
    d = load_run(bag)
    assert d.complete
    n = 20001     # samples 0..20000 of 20 s at 1 kHz
    for topic, field in (('state', d.state), ('encoder', d.encoder)):
        missing = np.setdiff1d(np.arange(n), field['sample'])
        assert missing.size == 0, (f'{topic}: {missing.size} of {n} samples missing, '
                                   f'{missing[:3]} .. {missing[-3:]}')
    ticks = np.setdiff1d(np.arange(0, n, 2), d.command['sample'])
    assert ticks.size == 0, f'motor_command: {ticks.size} controller ticks missing'


def test_a_recorder_stopped_longer_than_the_blocking_time_fails_the_lockstep_run_in_one_line(tmp_path):
    """A recorder that stands still for longer than a keep-all writer may wait (5 s, the profile's
    max_blocking_time) ends the lockstep run, not hangs it: the plant exits with one line saying
    why, the run fails naming the plant, and the bag is closed with what was recorded, in order."""
    from flexcart_runtime.data_qos import LOCKSTEP_BLOCKING_S
    from flexcart_tools.graph.rosenv import fastdds_profiles

    # The node-side bound and the profile's must agree (the plant waits as long at its end).
    assert f'<max_blocking_time><sec>{LOCKSTEP_BLOCKING_S:g}</sec>' in fastdds_profiles()
    r, bag = _lockstep_run_with_its_recorder_stopped(tmp_path, 30.0, LOCKSTEP_BLOCKING_S + 4.0)
    assert not r.ok
    assert 'plant' in r.message and 'could not be published' in r.message, r.message
    assert 'Traceback' not in (tmp_path / 'logs' / 'plant.log').read_text()
    # What reached the recorder before it stopped, without a gap (what it had not acknowledged
    # went with the plant's writers), and the analysis says the run ended early.
    d = load_run(bag)
    assert d.complete
    s = d.state['sample']
    assert s.size > 0 and (s == np.arange(s.size)).all()
    assert any('ends at' in p for p in d.problems), d.problems


@pytest.mark.parametrize('option, value, reason', [
    ('--poll-period', '0', '--poll-period must be in (0, 1] s, got 0.0'),
    ('--poll-period', '-1', '--poll-period must be in (0, 1] s, got -1.0'),
    ('--poll-period', 'nan', '--poll-period must be in (0, 1] s, got nan'),
    ('--poll-period', '5', '--poll-period must be in (0, 1] s, got 5.0'),
    ('--flush-interval', 'inf', '--flush-interval must be a finite number of s > 0, got inf')])
def test_the_recorder_refuses_a_poll_period_or_flush_interval_it_cannot_keep_in_one_line(tmp_path, option, value,
                                                                                          reason):
    # A poll period of 0 or less was taken as "no wait": the recorder span a core at 100 % with
    # nothing to record; an infinite flush interval never flushed, so a kill lost the whole bag.
    proc = subprocess.run([sys.executable, '-m', 'flexcart_recorder.recorder', '--bag', str(tmp_path / 'rec'),
                           option, value], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.strip() == f'recorder: error: {reason}', proc.stderr
    assert not (tmp_path / 'rec').exists()


@pytest.mark.parametrize('policy, expected', [(None, os.SCHED_BATCH), ('normal', os.SCHED_OTHER)])
def test_recorder_threads_run_at_sched_batch_unless_asked_otherwise(tmp_path, policy, expected):
    """Every thread of the recorder, the middleware's included (made after the policy was set),
    at SCHED_BATCH by default: its wake-ups, one per datagram, do not preempt the nodes."""
    proc = _start_recorder(tmp_path / 'rec', *(['--cpu-policy', policy] if policy else []))
    try:
        tids = [int(t) for t in os.listdir(f'/proc/{proc.pid}/task')]
        assert len(tids) > 3          # rclpy's and Fast DDS's threads are there by 'ready'
        assert {os.sched_getscheduler(t) for t in tids} == {expected}
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0


def test_an_older_encoder_sample_sent_during_a_round_of_takes_is_written_in_stamp_order(tmp_path):
    """The recorder takes its queues one after another. In lockstep the plant sends a tick's
    encoder sample k, then the sample between ticks, k - 1 (1 ms older), then the PlantStates: a
    round can take /encoder before k - 1 is sent and /plant_state after k is. Judged by the stamps
    after the round, k went into the bag before k - 1 (half of the recorded 2 s lockstep runs had
    1-3 such messages); the watermark is now that of the round's start. Replayed here, round by
    round, into a real bag that the mcap library reads back in file order."""
    from mcap.reader import make_reader
    from flexcart_recorder.bag import BagWriter
    from flexcart_recorder.ordering import Orderer
    from flexcart_runtime.wire import EncoderCountsWire, MotorCommandWire, PlantStateWire
    enc, cmd, state = EncoderCountsWire(2, 'plant'), MotorCommandWire('pd'), PlantStateWire(2)

    def e(ms):
        return 0, '/encoder', enc.pack(0, ms * 10**6, ms, [ms, ms])

    def c(ms):
        return 1, '/motor_command', cmd.pack(0, ms * 10**6, 0.5, ms)

    def s(ms):
        return 2, '/plant_state', state.pack(0, ms * 10**6, ms, [0.0, 0.0], [0.0, 0.0], 0.0, 0.0, 0.0, 0.0,
                                             [False, False], False, 0, 0, 0, ms - 1, 0.001)

    writer = BagWriter(tmp_path / 'bag')
    orderer = Orderer(writer, lambda topic, wait=0.0: {})
    orderer.msgtypes = {'/encoder': 'flexcart_msgs/msg/EncoderCounts', '/motor_command': 'flexcart_msgs/msg/MotorCommand',
                        '/plant_state': 'flexcart_msgs/msg/PlantState'}
    # Each round in the recorder's order of topics: /encoder, /motor_command, /plant_state.
    rounds = [[e(126), e(125), c(124), s(125), s(126)],
              [e(128), c(126), c(128), s(127), s(128)],   # /encoder taken before the plant sent 127
              [e(127), e(130), e(129), c(130), s(129), s(130)],
              [e(132), e(131), c(132), s(131), s(132)]]
    t = 100.0
    for taken in rounds:
        orderer.begin_round()
        for sub, topic, raw in taken:
            orderer.add(sub, topic, raw, {}, t)
        t += 0.02
        orderer.release(t)
    orderer.release(t, final=True)
    writer.close()
    with open(tmp_path / 'bag' / 'bag_0.mcap', 'rb') as f:
        written = [(m.log_time, ch.topic) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert [ns for ns, _ in written] == sorted(ns for ns, _ in written)
    assert len(written) == sum(map(len, rounds)) and orderer.late == 0


def test_a_topic_whose_writers_were_gone_at_its_first_message_is_looked_up_once_with_a_wait(tmp_path):
    """A topic's QoS is looked up at its first message taken, waiting up to 0.5 s for a graph
    cache that lags; when that found no writer (they had gone: a run's last messages), the
    release looks once more without waiting again (it waited 0.5 s a second time: a composed
    run's shutdown took 1.04 s for two /diagnostics messages)."""
    from flexcart_recorder.bag import BagWriter
    from flexcart_recorder.ordering import Orderer
    from flexcart_runtime.wire import MotorCommandWire
    lookups = []

    def publishers(topic, wait=0.0):
        lookups.append((topic, wait))
        return {}
    writer = BagWriter(tmp_path / 'bag')
    orderer = Orderer(writer, publishers)
    orderer.msgtypes = {'/motor_command': 'flexcart_msgs/msg/MotorCommand'}
    orderer.begin_round()
    orderer.add(0, '/motor_command', MotorCommandWire('pd').pack(0, 2_000_000, 0.5, 2), {}, 100.0)
    assert orderer.release(100.02, final=True) == 1
    writer.close()
    assert lookups == [('/motor_command', 0.5), ('/motor_command', 0.0)]


@pytest.mark.parametrize('closed', [True, False])
def test_a_channel_registered_in_a_chunk_without_its_messages_is_found(tmp_path, closed):
    """A writer may register a channel in a chunk that holds none of its messages (rosbag2's MCAP
    plugin registers a topic when it is created; the recorder did so for one version of this
    change). flexcart's reader walks a chunk's records only for channels it has not met, so such a
    channel's messages were counted under no topic. Built here with the mcap library: channel /b's
    record sits in a chunk of /a's messages; its messages come in the next chunk. Read back from
    the summary when the file is closed, else from the chunks' records."""
    from mcap.writer import CompressionType, Writer
    from flexcart_tools import mcapio
    path = tmp_path / 'late_channel.mcap'
    with open(path, 'wb') as f:
        w = Writer(f, chunk_size=256, compression=CompressionType.NONE)
        w.start(profile='ros2', library='test')
        schema = w.register_schema('std_msgs/msg/String', 'ros2msg', b'string data')
        a = w.register_channel('/a', 'cdr', schema)
        w.add_message(a, log_time=1, data=b'a' * 300, publish_time=1)        # chunk 1: /a's record, its message
        b = w.register_channel('/b', 'cdr', schema)
        w.add_message(a, log_time=2, data=b'a' * 300, publish_time=2)        # chunk 2: /b's record, no /b message
        for t in (3, 4, 5):
            w.add_message(b, log_time=t, data=b'b' * 300, publish_time=t)    # chunks 3-5: /b's messages
        w.add_message(a, log_time=6, data=b'a' * 300, publish_time=6)
        if closed:
            w.finish()
        else:
            f.flush()                  # a writer killed here: complete chunks, no summary
    scanned = mcapio.scan(path)
    topics = {ch.topic: scanned.count(cid) for cid, ch in scanned.channels.items()}
    assert topics == {'/a': 3, '/b': 3} if closed else topics['/b'] == 3


def test_the_orderer_writes_up_to_the_watermark_inclusive_and_equal_stamps_in_arrival_order():
    """The ordering stage sorts what it holds by (stamp, arrival) and writes every message whose
    stamp is at most the watermark (the least of the subscriptions' latest stamps when the round
    began). Hand-made: /a brings 5 and 7 ms, /b brings 7 ms twice, then 5 and 9 ms; the
    watermark is then min(7, 9) = 7 ms, so everything but /b's 9 ms is written, 5 ms before 7 ms,
    and messages of one stamp in the order they were taken."""
    import struct
    from flexcart_recorder.ordering import Orderer

    class Topic:
        def __init__(self, name):
            self.name = name

    class Writer:
        def __init__(self):
            self.topics = {n: Topic(n) for n in ('/a', '/b')}
            self.written = []

        def write_many(self, items):
            self.written += [raw[12:].decode() for _, _, raw in items]

    def raw(ms, tag):      # CDR little endian: encapsulation, stamp (sec, nanosec), then a payload
        return b'\x00\x01\x00\x00' + struct.pack('<iI', 0, ms * 10**6) + tag.encode()

    writer = Writer()
    orderer = Orderer(writer, lambda topic, wait=0.0: {})
    orderer.begin_round()
    for sub, topic, ms, tag in [(0, '/a', 5, 'a5'), (0, '/a', 7, 'a7'), (1, '/b', 7, 'b7 first'),
                                (1, '/b', 7, 'b7 second'), (1, '/b', 5, 'b5'), (1, '/b', 9, 'b9')]:
        orderer.add(sub, topic, raw(ms, tag), {}, 100.0)
    orderer.caught_up = 100.0
    orderer.begin_round()
    assert orderer.release(100.01) == 5
    assert writer.written == ['a5', 'b5', 'a7', 'b7 first', 'b7 second']
    assert orderer.release(100.01, final=True) == 1
    assert writer.written[-1] == 'b9' and orderer.late == 0


def write_two_controller_bag(path, mode='realtime'):
    """A run in which the plant applied only the commands of 'pd#1-aaaa' (its PlantState says
    which: the sample, stamp and voltage of the command applied at each sample), while 'pd#2-bbbb'
    (a token of the same length) sent 9 V and 'rogue' (another length) 7 V, all refused."""
    ts = typestore()
    E, C, S = (ts.types[t] for t in (ENC, CMD, ST))
    t_of = lambda k: 5 * 10**9 + k * 10**6                       # noqa: E731
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        w.set_custom_data('mode', mode)
        w.set_custom_data('recording', 'complete')
        conns = {t: w.add_connection('/' + {ENC: 'encoder', CMD: 'motor_command', ST: 'plant_state'}[t], t,
                                     typestore=ts) for t in (ENC, CMD, ST)}
        for k in range(100):
            h = _header(ts, t_of(k), '')
            w.write(conns[ENC], t_of(k), ts.serialize_cdr(E(header=h, sample=k, counts=np.array([k, k], dtype=np.int32)), ENC))
            a = k - (k % 2) - 2                                     # the command applied at sample k
            applied = a >= 0
            m = S(header=h, sample=k, position=np.array([k * 1e-4, k * 1e-4]), velocity=np.zeros(2), current=0.0,
                  voltage=0.0, power=0.0, commanded_voltage=2.0 + a / 100 if applied else 0.0,
                  at_end_stop=np.zeros(2, dtype=bool), command_timed_out=False, rejected_commands=k,
                  foreign_commands=k, implausible_commands=0, command_sample=a if applied else -1,
                  command_age=(t_of(k) - t_of(a)) * 1e-9 if applied else float('nan'))
            w.write(conns[ST], t_of(k), ts.serialize_cdr(m, ST))
            if k % 2 == 0:
                for source, v, late in (('pd#1-aaaa', 2.0 + k / 100, 0), ('pd#2-bbbb', 9.0, 300_000),
                                        ('rogue', 7.0, 600_000)):
                    c = C(header=_header(ts, t_of(k) + (0 if mode == 'lockstep' else late), source),
                          voltage=v, sample=k)
                    w.write(conns[CMD], t_of(k) + late, ts.serialize_cdr(c, CMD))
    return path


@pytest.mark.parametrize('mode', ['realtime', 'lockstep'])
def test_commands_the_plant_never_applied_are_not_the_run_s_commands(tmp_path, mode):
    """A second controller's refused 9 V once made analyze report |command| 9.000 V (every
    message of the first one's length was taken as the run's), and a source of another token
    length was dropped from the bag's tables without a word."""
    from flexcart_tools.analysis import analyze_run
    from flexcart_tools.bagfiles import export
    bag = write_two_controller_bag(tmp_path / 'b', mode)
    d = load_run(bag)
    out = analyze_run(d, 0.01)
    assert out['peaks']['command'] == pytest.approx(2.98, abs=1e-12)      # pd#1's largest, sample 98
    assert d.command['voltage'][d.command['applied']].max() == pytest.approx(2.98, abs=1e-12)
    assert d.command['sources'] == ['pd#1-aaaa', 'pd#2-bbbb', 'rogue']
    assert not any('layout' in p for p in d.problems), d.problems
    csv = export(bag, 'csv', tmp_path / 'x')
    rows = np.genfromtxt(tmp_path / 'x' / 'motor_command.csv', delimiter=',', names=True)
    assert rows.size == 150                                               # every command, as sent
    assert rows['source_applied'].sum() == 50
    assert set(rows['voltage_V'][rows['source_applied'] == 1]) == {2.0 + k / 100 for k in range(0, 100, 2)}
    assert csv


def test_csv_export_writes_nanosecond_stamps_exactly(tmp_path):
    # A realtime bag's stamps (~1.8e18 ns) went through float64 on the way to the file: 2,996 of
    # 3,001 encoder rows were off by up to 128 ns.
    from flexcart_tools.bagfiles import export
    t0 = 1_798_178_043_369_354_961
    bag = write_bag(tmp_path / 'b', t0_ns=t0)
    export(bag, 'csv', tmp_path / 'x')
    for topic, step in (('encoder', 1), ('plant_state', 1), ('motor_command', 2)):
        lines = (tmp_path / 'x' / f'{topic}.csv').read_text().splitlines()
        col = lines[0].split(',').index('stamp_ns')
        stamps = [int(ln.split(',')[col]) for ln in lines[1:]]
        assert stamps == [t0 + k * 10**6 for k in range(0, 50, step)], topic


def test_bag_info_reads_a_sqlite3_bag_whose_path_has_a_hash_without_writing_beside_it(tmp_path):
    # The URI file:<path>?mode=ro was not escaped: after '#' the rest was a fragment, the database
    # 'rec' was opened read-write (and created, empty, beside the bag), and the bag called corrupt.
    import json
    bag = write_bag(tmp_path / 'rec', custom={'recording': 'complete', 'setpoint': '0.01'}, n_carts=2)
    bag = bag.rename(tmp_path / 'rec#2')       # rosbags' Writer has the same flaw: it wrote 'rec'
    before = sorted(p.name for p in tmp_path.iterdir())
    flexcart = str(ROOT / 'tools' / 'flexcart')
    proc = subprocess.run([flexcart, 'bag', 'info', str(bag), '--json'], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert sum(t['count'] for t in json.loads(proc.stdout)['topics']) == 125
    proc = subprocess.run([flexcart, 'analyze', str(bag)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "cannot open a path with '#'" in proc.stderr, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_analyze_refuses_a_params_file_that_does_not_exist(tmp_path):
    # It used the shipped rig.yaml instead, exit 0 (a bag's own params_file from another machine
    # may be missing; one given on the command line must be there).
    bag = write_bag(tmp_path / 'b', n_carts=2, custom={'setpoint': '0.01', 'recording': 'complete'})
    proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'analyze', str(bag), '--params', str(tmp_path / 'no.yaml')],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and 'does not exist' in proc.stderr, proc.stderr


@pytest.mark.parametrize('n, drop, message', [(51, 20, '1 of 26 controller ticks missing'),
                                             (50, 20, '1 of 25 controller ticks missing'), (51, None, None)])
def test_a_missing_controller_tick_is_reported_also_when_the_last_sample_is_a_tick(tmp_path, n, drop, message):
    # Samples 0..50 at D = 2 have 26 ticks (the plant waits for the answer to a last sample on a
    # tick, and the bag holds it); 25 were expected, so one tick missing went unsaid.
    meta = {'mode': 'lockstep', 'plant_rate': '1000', 'controller_rate': '500', 'recording': 'complete',
            'duration': str((n - 1) / 1000)}
    d = load_run(write_bag(tmp_path / 'b', n=n, n_carts=2, custom=meta, drop_command=drop))
    ticks = [p for p in d.problems if 'controller ticks' in p]
    assert ticks == ([f'motor_command: {message}'] if message else []), d.problems


def test_a_run_cut_short_on_a_tick_may_lack_that_tick_s_answer(tmp_path):
    # Ctrl-C: the plant published sample 50 (a tick) and stopped before its answer came.
    meta = {'mode': 'lockstep', 'plant_rate': '1000', 'controller_rate': '500', 'recording': 'complete',
            'duration': '300'}
    d = load_run(write_bag(tmp_path / 'b', n=51, n_carts=2, custom=meta, drop_command=50))
    assert not [p for p in d.problems if 'controller ticks' in p], d.problems


BAD_STRUCTURE = [
    (b'\xff\xfe not text', 'metadata.yaml unreadable'),
    (b'rosbag2_bagfile_information: hello\n', 'no rosbag2_bagfile_information mapping'),
    (b'rosbag2_bagfile_information:\n  custom_data: [1, 2, 3]\n', 'custom_data is not a mapping'),
    (b'rosbag2_bagfile_information:\n  topics_with_message_count: [1]\n', 'topics_with_message_count')]
BAD_VALUES = [   # what the figures are computed from (bag info shows custom_data as text)
    (b'rosbag2_bagfile_information:\n  custom_data: {plant_rate: "0", setpoint: "0.01"}\n', 'plant_rate'),
    (b'rosbag2_bagfile_information:\n  custom_data: {duration: "1e308", setpoint: "0.01"}\n', 'duration'),
    (b'rosbag2_bagfile_information:\n  custom_data: {kp: [1, 2], setpoint: "0.01"}\n', 'kp'),
    (b'rosbag2_bagfile_information:\n  custom_data: {encoder_resolution: "-1e-3", setpoint: "0.01"}\n',
     'encoder_resolution')]
CASES = ([(c, m, w) for c in (['analyze'], ['bag', 'info'], ['bag', 'export', '--format', 'csv']) for m, w in BAD_STRUCTURE]
         + [(c, m, w) for c in (['analyze'], ['bag', 'export', '--format', 'csv']) for m, w in BAD_VALUES])


@pytest.mark.parametrize('command, metadata, words', CASES)
def test_a_metadata_file_that_is_no_rosbag2_metadata_is_one_line(tmp_path, command, metadata, words):
    # Each was a traceback ('internal error'), or, for a negative resolution, "sse 4500.00 %".
    bag = write_bag(tmp_path / 'b', n_carts=2, custom={'setpoint': '0.01'})
    (bag / 'metadata.yaml').write_bytes(metadata)
    extra = ['--out', str(tmp_path / 'x')] if 'export' in command else []
    proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), *command, str(bag), *extra],
                          capture_output=True, text=True, timeout=60)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and words in lines[0], proc.stderr


def test_a_bag_holding_two_rigs_is_refused_naming_both_topics(tmp_path):
    # /encoder and /rig2/encoder: the figures were silently /rig2's.
    ts = typestore()
    E = ts.types[ENC]
    path = tmp_path / 'two'
    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        for topic in ('/encoder', '/rig2/encoder'):
            c = w.add_connection(topic, ENC, typestore=ts)
            for k in range(3):
                m = E(header=_header(ts, k * 10**6, ''), sample=k, counts=np.array([k, k], dtype=np.int32))
                w.write(c, k * 10**6, ts.serialize_cdr(m, ENC))
    with pytest.raises(BagError, match=r'EncoderCounts on two topics \(/encoder, /rig2/encoder\)'):
        load_run(path, need=())


def test_export_and_analyze_run_inside_the_bag_name_their_files_after_it(tmp_path):
    # Path('.').name is '': `bag export .` wrote '-export/.mat', `analyze . --out .` '_run.png'.
    bag = write_bag(tmp_path / 'run7', n_carts=2, custom={'setpoint': '0.01', 'recording': 'complete'})
    flexcart = str(ROOT / 'tools' / 'flexcart')
    proc = subprocess.run([flexcart, 'bag', 'export', '.', '--format', 'mat'], cwd=bag, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / 'run7-export' / 'run7.mat').is_file()
    proc = subprocess.run([flexcart, 'analyze', '.', '--out', str(tmp_path / 'fig')], cwd=bag, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / 'fig' / 'run7_run.png').is_file()


def test_bag_info_prints_start_end_and_duration_to_the_nanosecond(tmp_path):
    # Printed through a float: "(1798178043.212434530)" for ...212434336.
    t0 = 1_798_178_043_212_434_336
    bag = write_bag(tmp_path / 'b', custom={'recording': 'complete'}, t0_ns=t0)
    text = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'bag', 'info', str(bag)], capture_output=True,
                          text=True, timeout=60).stdout
    assert '(1798178043.212434336)' in text and f'({(t0 + 49 * 10**6) // 10**9}.261434336)' in text, text
    assert 'Duration:          0.049000000s' in text, text


def test_a_plant_killed_between_a_tick_s_encoder_messages_and_its_states_leaves_a_plausible_bag():
    """The plant sends a controller tick's D encoder messages before their PlantStates: SIGKILLed
    between the two, its bag had the encoder 2 samples ahead (1702 against 1700), and analyze
    refused 2 of 5 such bags as implausible. One tick ahead is what the rig does; more is not."""
    from flexcart_tools.analysis import implausible_reasons
    from flexcart_tools.bags import RunData

    def bag(encoder_last, state_last, controller_rate=500.0):
        data = RunData.__new__(RunData)
        data.meta = {'plant_rate': 1000.0, 'controller_rate': controller_rate}
        data.encoder = {'sample': np.arange(encoder_last + 1), 'counts': np.zeros((encoder_last + 1, 2), np.int32)}
        data.state = {'sample': np.arange(state_last + 1), 'stamp': np.arange(state_last + 1)}
        return data
    assert implausible_reasons(bag(1702, 1700)) == []
    assert implausible_reasons(bag(1703, 1700)) == ['encoder sample numbers up to 1703, the plant reached 1700']
    assert implausible_reasons(bag(1704, 1700, controller_rate=250.0)) == []
