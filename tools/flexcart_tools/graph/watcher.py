"""How the launcher follows a run: from the ROS graph, not from the nodes' log lines.

The launcher's watch (flexcart_recorder.graph_watch.GraphWatch) runs on a ROS node beside the
rig: with a bag, on the recorder's (`recorder --report-fd FD`: its reports on a pipe of the
launcher's; no process of its own, so nothing more competes with the nodes' start-up), without
one, on the watcher, a small ROS node of the launcher's, `python -m flexcart_tools.graph.watcher`,
started beside the plant (with the plant's wrapper and environment: same domain, Fast DDS
profile, discovery range and static peers, the same network namespace or host). Either way it
sees the graph the rig's nodes see, also when the launcher's own process is elsewhere
(test_multihost: the nodes in network namespaces the launcher's loopback does not reach; the
recorder records the plant, so it sees it wherever it runs). It keeps ROS out of the launcher's
process too (several run_graph calls in threads of one process, each on its domain).

What it follows, each reported once as a JSON line (the watcher's stdout; its logs go to stderr):
- the rig's nodes appearing in the graph ({"event": "node", "name": "plant"});
- the plant's `plant_progress` (flexcart_msgs/PlantProgress, transient local): the match of
  that writer with the watch's reader ({"event": "following"}), then every message
  ({"event": "progress", "sample", "time", "finished"});
- the recorder's topics and matches ({"event": "recorder", "topics", "matched"}): said by the
  recorder hosting the watch, or read by the watcher from `recorder_status`
  (flexcart_msgs/RecorderStatus, transient local).
The recorder's own matches are what open the start gate: whether the recorder's reader of
motor_command has matched the controller's writer is something only the recorder knows (the
graph lists both endpoints as soon as either side announced them).

The watcher ends on SIGINT/SIGTERM or when its stdin closes (the launcher went away).
`Watch` is the launcher's side: it reads those lines and keeps the state with arrival times.
"""
from __future__ import annotations

import argparse
import json
import os
import select
import signal
import sys
import threading
import time

GRAPH_PERIOD = 0.02    # s between looks at the graph until every node is in it (= graph_watch's)


class Watch:
    """The launcher's view of a run, from the watcher's lines (on_line, from the pump thread).

    events: 'node: event' -> time.monotonic() of its first report (the start-up breakdown);
    first_progress / last_progress: arrival of the plant's first / latest progress message."""

    def __init__(self):
        self.events: dict[str, float] = {}
        self.following = threading.Event()     # the plant's progress writer reaches the watcher
        self.finished = threading.Event()      # the plant's last sample is out
        self.sample = 0
        self.time = 0.0                        # simulated s of the plant's latest progress
        self.first_progress = None
        self.last_progress = None
        self.recorder_topics = None            # None until the recorder reported
        self.recorder_matched: set[str] = set()
        self.other_lines: list[str] = []       # anything not an event (kept for the log)
        self.failure = None                    # (node, message): a composed graph's node that failed

    def on_line(self, line: str) -> None:
        now = time.monotonic()
        try:
            event = json.loads(line)
            kind = event['event']
        except (ValueError, KeyError, TypeError):
            self.other_lines.append(line)
            return
        if kind == 'node':
            self.events.setdefault(f'{event["name"]}: in the graph', now)
        elif kind == 'following':
            self.events.setdefault('watcher: following the plant', now)
            self.following.set()
        elif kind == 'recorder':
            self.events.setdefault('recorder: subscribed', now)
            for topic in event['matched']:
                self.events.setdefault(f'recorder: matched {topic}', now)
            self.recorder_matched.update(event['matched'])
            self.recorder_topics = list(event['topics'])
        elif kind == 'progress':
            if self.first_progress is None:
                self.first_progress = now
            self.last_progress = now
            self.sample, self.time = int(event['sample']), float(event['time'])
            if event['finished']:
                self.finished.set()
        elif kind == 'failed':
            self.failure = (str(event['node']), str(event['message']))

    @property
    def started(self) -> bool:
        """The plant's first sample is out (in lockstep: answered)."""
        return self.first_progress is not None


def watcher_argv(python: str, namespace: str) -> list[str]:
    return [python, '-X', 'faulthandler', '-m', 'flexcart_tools.graph.watcher', '--namespace', namespace]


# ------------------------------------------------------------------------------ the watcher node

def _say(**event) -> None:
    sys.stdout.write(json.dumps(event) + '\n')
    sys.stdout.flush()


def _stdin_closed() -> bool:
    """The launcher never writes to the watcher's stdin: readable means end of file, it is gone.
    (Polled, not read in a thread: a thread blocked in a read of stdin aborts the interpreter's exit.)"""
    try:
        readable, _, _ = select.select([sys.stdin], [], [], 0)
        return bool(readable) and os.read(sys.stdin.fileno(), 1) == b''
    except (OSError, ValueError):   # no stdin at all
        return False


def follow(stop: list, namespace: str) -> None:
    """Create the watcher node and report what it sees until `stop` is not empty."""
    import rclpy
    from flexcart_msgs.msg import RecorderStatus
    from flexcart_recorder.graph_watch import GraphWatch
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('flexcart_launcher_watcher', namespace=namespace or None)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        watch = GraphWatch(node, _say)
        node.create_subscription(RecorderStatus, 'recorder_status',
                                 lambda m: watch.recorder(m.topics, m.matched), watch.qos)
        while not stop and not _stdin_closed():
            executor.spin_once(timeout_sec=0.1 if watch.settled else GRAPH_PERIOD)
            watch.look()
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()


def main(argv=None) -> int:
    stop: list = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda s, f: stop.append(s))
    # The launcher starts the watcher with both blocked (processes.popen_holding_stop_signals):
    # a stop during the imports waits until here, then ends it cleanly.
    from flexcart_runtime.node_entry import stop_with_launcher, without_code_generator
    stop_with_launcher()
    without_code_generator()       # before follow() loads rclpy: see node_entry
    signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))
    parser = argparse.ArgumentParser(prog='python -m flexcart_tools.graph.watcher', description=__doc__.splitlines()[0])
    parser.add_argument('--namespace', default='', help='namespace of the rig')
    args = parser.parse_args(argv)
    follow(stop, args.namespace)
    return 0


if __name__ == '__main__':
    sys.exit(main())
