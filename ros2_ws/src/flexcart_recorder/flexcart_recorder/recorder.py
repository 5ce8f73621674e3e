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

Order (ordering.py): bag timestamps are the messages' header stamps (/clock: its time), not arrival times, so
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
(final metadata.yaml, `recording: complete`).

Status: on `recorder_status` (flexcart_msgs/RecorderStatus, transient local) the topics it
subscribed to and those with a publisher matched, for the launcher (which opens the plant's
start gate once motor_command is matched); the same as log lines `recorder: ready` and
`recorder: matched TOPIC` for people.

Launcher's watch (`--report-fd FD`, what `flexcart run --bag` passes): the recorder also does
the launcher's watcher's job (graph_watch.py: the rig's nodes in the graph, the plant's
plant_progress, its own matches) and writes it as JSON lines on that file descriptor, so no
watcher process starts beside the nodes.
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import sqlite3
import sys
import threading
import time
from pathlib import Path

from .bag import DEFAULT_STORAGE, STORAGES, BagWriter, qos_dict
from .msgdefs import DEFAULT_TOPICS, MSG_TYPES
from .ordering import HOLD, Orderer

GRAPH_PERIOD = 0.5      # s between looks for best-effort writers
QOS_PERIOD = 1.0        # s between updates of the topics' publishers (metadata lists them all)
CATCH_UP_BATCH = 200    # messages in one take that mean the recorder is behind: take again at once
DRAIN_IDLE = 0.2        # s with nothing taken that ends the drain after a stop
MAX_POLL_PERIOD = 1.0   # s, the longest --poll-period (see options)


def _message_class(msgtype: str):
    pkg, _, name = msgtype.split('/')
    module = __import__(f'{pkg}.msg', fromlist=[name])
    return getattr(module, name)


class Recorder:
    """The recorder node: raw subscriptions to the topics, the ordering stage, the bag."""

    def __init__(self, node, writer: BagWriter, topics, watch=None):
        from flexcart_msgs.msg import RecorderStatus
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        self.node = node
        self.writer = writer
        self.watch = watch              # the launcher's watch it hosts (graph_watch.GraphWatch), or None
        self.orderer = Orderer(writer, self.publishers)
        self.subs = []                  # (subscription, message class, topic name, reliable)
        self.best_effort: set[str] = set()
        self._status_msg = RecorderStatus
        self.status = node.create_publisher(RecorderStatus, 'recorder_status', QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        for topic in topics:
            self.subscribe(topic, ReliabilityPolicy.RELIABLE)
        self.unmatched = {name for _, _, name, _ in self.subs}
        self.matched: list[str] = []
        self.publish_status()
        print('recorder: ready', flush=True)
        # The type hashes for the bag (rosbags' type store: 0.2-0.3 s of imports) while discovery
        # runs: done at the first message, that CPU work fell into the run's start (a recorded 2 s
        # lockstep run was 1.14x slower; alternated pairs).
        threading.Thread(target=writer.prepare_types, args=(sorted(set(self.orderer.msgtypes.values())),),
                         name='recorder type store', daemon=True).start()

    def publishers(self, topic: str, wait: float = 0.0) -> dict:
        """Offered QoS of the topic's publishers by gid. wait: the graph cache can lag the first
        message (it learns endpoints from another topic): look again for up to this long."""
        t_end = time.monotonic() + wait
        while True:
            try:
                infos = self.node.get_publishers_info_by_topic(topic)
            except Exception:  # the graph query failed: the topic is recorded without its QoS
                infos = []
            if infos or time.monotonic() >= t_end:
                return {bytes(i.endpoint_gid).hex(): qos_dict(i.qos_profile) for i in infos}
            time.sleep(0.01)

    def subscribe(self, topic: str, reliability) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        msgtype = MSG_TYPES.get(topic) or self.orderer.msgtypes[topic]
        cls = _message_class(msgtype)
        # KEEP_ALL: the middleware holds what the recorder has not taken yet instead of
        # overwriting it. The callback is never run: the loop takes the messages itself.
        qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=reliability,
                         durability=DurabilityPolicy.VOLATILE)
        sub = self.node.create_subscription(cls, topic, lambda raw: None, qos, raw=True)
        self.orderer.msgtypes[sub.topic_name] = msgtype
        self.subs.append((sub, cls, sub.topic_name, reliability == ReliabilityPolicy.RELIABLE))

    def publish_status(self) -> None:
        msg = self._status_msg()
        msg.topics = sorted({name for _, _, name, _ in self.subs})
        msg.matched = list(self.matched)
        self.status.publish(msg)
        if self.watch is not None:
            self.watch.recorder(msg.topics, msg.matched)

    def report_matches(self) -> None:
        """A recorded topic has its first publisher: say so (status topic and log line)."""
        new = [name for sub, _, name, _ in self.subs if name in self.unmatched and sub.get_publisher_count() > 0]
        for name in new:
            print(f'recorder: matched {name}', flush=True)
            self.unmatched.discard(name)
            self.matched.append(name)
        if new:
            self.publish_status()

    def look_for_best_effort_writers(self) -> None:
        """A best-effort writer never matches a reliable subscription: give its topic a best-effort one."""
        from rclpy.qos import ReliabilityPolicy
        for sub, _, name, reliable in list(self.subs):
            if not reliable or name in self.best_effort:
                continue
            try:
                infos = self.node.get_publishers_info_by_topic(name)
            except Exception:  # the graph query failed: look again next time
                continue
            if any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos):
                self.best_effort.add(name)
                self.orderer.dedup_topics.add(name)
                self.subscribe(name, ReliabilityPolicy.BEST_EFFORT)
                print(f'recorder: best-effort writer on {name}: recording it with a best-effort subscription too',
                      flush=True)

    def take_all(self) -> int:
        taken = 0
        orderer = self.orderer
        orderer.begin_round()
        for index, (sub, cls, name, _) in enumerate(self.subs):
            now = time.monotonic()
            handle = sub.handle
            take = handle.take_message
            got = []
            with handle:
                while (message := take(cls, True)) is not None:
                    got.append(message)
            if got:
                orderer.add_many(index, name, got, now)
                taken += len(got)
        return taken

    def update_qos(self) -> None:
        for name in list(self.writer.topics):
            self.writer.update_qos(name, self.publishers(name))

    def start(self, flush_interval: float) -> None:
        """Before the first poll(): the clocks of the periodic work, a first look at the graph."""
        self.flush_interval = flush_interval
        self._last_flush = self._last_graph = time.monotonic()
        self._last_qos = 0.0
        self.look_for_best_effort_writers()

    def poll(self, pause: float = 0.0) -> int:
        """One round of the recording: report new matches, look at the graph now and then, take
        every queue, release what is in order, flush every flush_interval; the messages taken.

        pause: s to sleep between the take and the release when the take was small (record()'s
        poll period). A composed graph calls poll() from a timer of its executor with no pause
        (recorder_poll_timer): the timer's period is the poll period there."""
        if self.unmatched:
            self.report_matches()
        if self.watch is not None:
            self.watch.poll()
        if time.monotonic() - self._last_graph >= GRAPH_PERIOD:
            self.look_for_best_effort_writers()
            self._last_graph = time.monotonic()
        t_take = time.monotonic()
        n_taken = self.take_all()
        # Everything published before t_take has now been taken, on every topic.
        self.orderer.caught_up = t_take
        if n_taken < CATCH_UP_BATCH and pause > 0:
            time.sleep(pause)
        self.orderer.release(time.monotonic())
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval:
            self.orderer.release(now)
            if now - self._last_qos >= QOS_PERIOD:     # publishers that came later
                self._last_qos = now
                self.update_qos()
            self.writer.flush()
            self._last_flush = time.monotonic()
        return n_taken

    def record(self, stop: dict, flush_interval: float, poll_period: float) -> None:
        """Take, order and write until `stop['flag']`: poll() in a loop.

        Poll instead of waking per message: the middleware queues what arrives (keep-all) and the
        recorder takes it in batches, ~1/poll_period wake-ups a second instead of one per message,
        which leaves the CPU to the plant and controller. Only a large batch (the recorder is
        behind) is followed by another take at once."""
        self.start(flush_interval)
        while not stop['flag']:
            self.poll(poll_period)

    def writers_gone(self) -> bool:
        """No topic has a publisher left: nothing more can arrive."""
        return all(sub.get_publisher_count() == 0 for sub, _, _, _ in self.subs)

    def drain_and_close(self) -> None:
        """After a stop: keep taking until the middleware has had nothing for DRAIN_IDLE s, or at
        once when a take found nothing and every writer is gone (the launcher stops the recorder
        after the nodes, which wait for their readers to acknowledge every message before they
        exit: what they sent is in the recorder's queues by then), write everything, close the bag."""
        idle_since = time.monotonic()
        while time.monotonic() - idle_since < DRAIN_IDLE:
            if self.take_all():
                idle_since = time.monotonic()
            elif self.writers_gone():
                break
            else:
                time.sleep(0.01)
        self.orderer.release(time.monotonic(), final=True)
        self.update_qos()
        if self.orderer.late and self.writer.storage == 'mcap':
            # taken more than HOLD after messages with later stamps (a starved recorder or a
            # stalled node): said, not hidden; MCAP readers order by the index's log times
            self.writer.custom['out_of_stamp_order'] = str(self.orderer.late)
        self.writer.close(resort=self.orderer.late > 0)


def run(bag: Path, topics, flush_interval: float, custom_data: dict[str, str], namespace: str = '',
        poll_period: float = 0.02, storage: str = DEFAULT_STORAGE, report=None) -> int:
    """report: a text stream for the launcher's watch (None: no watch)."""
    import rclpy
    from rclpy.node import Node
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
    from flexcart_runtime.node_entry import stop_with_launcher
    stop_with_launcher()           # a SIGKILLed launcher: SIGTERM, then drain and close as above

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = Node('flexcart_recorder', namespace=namespace or None)
    writer = BagWriter(bag, custom_data, storage)
    status = 0
    try:
        watch = None
        if report is not None:
            from .graph_watch import GraphWatch, json_line_writer
            watch = GraphWatch(node, json_line_writer(report))
        recorder = Recorder(node, writer, topics, watch)
        try:
            recorder.record(stop, flush_interval, poll_period)
            recorder.drain_and_close()
        except WRITE_ERRORS as exc:
            status = write_failed(writer, bag, exc)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if status == 0:
        say_closed(recorder, bag)
    return status


WRITE_ERRORS = (OSError, sqlite3.Error)     # what writing the bag can raise (disk full, I/O)


def write_failed(writer: BagWriter, bag: Path, exc: BaseException) -> int:
    """A write failure: the bag cut back to its last flush (metadata: incomplete), one error
    line; the exit status (2)."""
    writer.fail(exc)
    print(f'recorder: error: writing {bag} failed ({type(exc).__name__}: {exc}); the bag keeps the '
          f'{writer.written} messages of its last flush (metadata says recording: incomplete)',
          file=sys.stderr, flush=True)
    return 2


def say_closed(recorder: Recorder, bag: Path) -> None:
    late = recorder.orderer.late
    extra = (f', {late} out of stamp order' if late else '')
    print(f'recorder: closed {bag} ({recorder.writer.written} messages{extra})', flush=True)


def parse_meta(items) -> dict[str, str]:
    out = {}
    for item in items or ():
        key, sep, value = item.partition('=')
        if not sep or not key:
            raise ValueError(f'--meta expects key=value, got {item!r}')
        out[key] = value
    return out


def options(argv=None):
    """The recorder's command line, parsed and checked: (args, custom data). Raises ValueError
    with the one-line reason on a bad one (the composed graph parses its recorder's with it too)."""
    parser = argparse.ArgumentParser(prog='python -m flexcart_recorder.recorder', description=__doc__.splitlines()[0])
    parser.add_argument('--bag', required=True, help='bag directory to create (must not exist)')
    parser.add_argument('--storage', choices=tuple(STORAGES), default=DEFAULT_STORAGE,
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
    parser.add_argument('--cpu-policy', choices=CPU_POLICIES, default='batch',
                        help="the process's scheduling policy: 'batch' (SCHED_BATCH, default: its wake-ups "
                             "do not preempt the nodes) or 'normal' (SCHED_OTHER)")
    parser.add_argument('--cpu-affinity', metavar='CPUS',
                        help="the CPUs the recorder's threads run on, e.g. 1 or 1-3 (default: every CPU)")
    parser.add_argument('--report-fd', type=int, metavar='FD',
                        help="also host the launcher's watch: its JSON lines on this file descriptor")
    args = parser.parse_args(argv)
    bag = args.bag = Path(args.bag)
    if bag.exists():
        raise ValueError(f'{bag} exists already, not overwriting')
    if not bag.parent.is_dir():
        raise ValueError(f'parent directory {bag.parent} does not exist')
    if not args.flush_interval > 0:
        raise ValueError('--flush-interval must be > 0')
    if not math.isfinite(args.flush_interval):
        # Never flushed: a recorder killed would leave nothing of the run.
        raise ValueError(f'--flush-interval must be a finite number of s > 0, got {args.flush_interval}')
    if not 0 < args.poll_period <= MAX_POLL_PERIOD:
        # 0 or less spun a core with nothing to take; a longer wait lets a lockstep run at several
        # times real time fill a keep-all reader's 5000 samples between two takes.
        raise ValueError(f'--poll-period must be in (0, {MAX_POLL_PERIOD:g}] s, got {args.poll_period}')
    for topic in args.topics:
        if topic not in MSG_TYPES:
            raise ValueError(f'unknown topic {topic} (known: {", ".join(MSG_TYPES)})')
    if args.cpu_affinity is not None:
        from flexcart_runtime.realtime import parse_cpu_list
        args.cpu_affinity = parse_cpu_list(args.cpu_affinity)
    return args, parse_meta(args.meta)


CPU_POLICIES = ('batch', 'normal')


def set_cpu_policy(policy: str) -> None:
    """The process's scheduling policy, set before rclpy makes its threads (they inherit it).

    'batch': SCHED_BATCH, the CPU share of SCHED_OTHER at nice 0, but a thread that wakes does not
    preempt the one running. The recorder's middleware thread wakes for every datagram (7 per
    lockstep controller tick); at SCHED_OTHER such a wake preempted the plant or the controller in
    the middle of a hand-off. Measured, 7 alternated pairs of recorded 20 s lockstep runs (the
    recorder started under `chrt -b 0` for 'batch'): 4.06-4.51x normal, 4.53-5.29x batch. (SCHED_IDLE
    was faster still, 5.0-5.3x, but gets almost no CPU beside busy processes, and a lockstep
    writer waits for its recorder at most 5 s.) A policy refused: one line, recording goes on."""
    if policy == 'normal':
        return
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (OSError, AttributeError) as exc:
        print(f'recorder: SCHED_BATCH not set ({exc}); recording at the default policy', flush=True)


def pin(cpus) -> None:
    """Every thread on `cpus`, before rclpy makes its threads (they inherit the affinity); not
    possible: one line, recording goes on on every CPU."""
    from flexcart_runtime import realtime
    got = realtime.apply(0, False, cpu_affinity=cpus)
    for problem in got.problems:
        print(f'recorder: {problem}', flush=True)
    if got.cpus:
        print(f'recorder: pinned to CPU {realtime.cpu_list(got.cpus)}', flush=True)


def main(argv=None) -> int:
    try:
        args, meta = options(argv)
    except ValueError as exc:
        print(f'recorder: error: {exc}', file=sys.stderr)
        return 2
    set_cpu_policy(args.cpu_policy)
    if args.cpu_affinity:
        pin(args.cpu_affinity)
    report = None
    if args.report_fd is not None:
        try:
            report = open(args.report_fd, 'w', buffering=1, closefd=True)
        except OSError as exc:
            print(f'recorder: error: --report-fd {args.report_fd}: {exc}', file=sys.stderr)
            return 2
    try:
        return run(args.bag, args.topics, args.flush_interval, meta, args.namespace, args.poll_period, args.storage,
                   report)
    finally:
        if report is not None:
            try:
                report.close()
            except OSError:  # the launcher went away: nobody reads it
                pass


def exit_main() -> None:
    """The recorder's process: main(), then exit without the interpreter's finalization (the bag
    is closed by then; tearing rclpy and numpy down cost ~0.14 s of every recorder's stop, time
    the launcher waits for), as the node executables end."""
    from flexcart_runtime.node_entry import exit_now, without_code_generator
    without_code_generator()       # before rclpy loads (run() imports it): see node_entry
    exit_now(main())


if __name__ == '__main__':
    exit_main()
