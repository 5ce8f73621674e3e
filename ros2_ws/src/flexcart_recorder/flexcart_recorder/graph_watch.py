"""The launcher's watch of a run, on a node that exists anyway (the recorder's, or the watcher's).

What it follows, each reported once as a JSON line through `write` (the launcher reads them:
flexcart_tools.graph.watcher.Watch):
- the rig's nodes appearing in the graph ({"event": "node", "name": "plant"});
- the plant's `plant_progress` (flexcart_msgs/PlantProgress, transient local): the match of
  that writer with this reader ({"event": "following"}), then every message
  ({"event": "progress", "sample", "time", "finished"});
- the recorder's topics and matches ({"event": "recorder", "topics", "matched"}), said by
  the recorder itself when it hosts the watch (`recorder`), else from its `recorder_status`.

Hosted by the recorder (`recorder --report-fd FD`, what `flexcart run --bag` does) the watch
costs no process of its own: no interpreter, no DDS participant starting beside the plant on a
2-core machine. The recorder has no executor: it calls `poll()` from its loop, which takes the
progress messages itself. The launcher's own watcher process (no recorder) spins an executor
instead, which runs `on_progress` as the subscription's callback.
"""
from __future__ import annotations

import json
import time

NODE_NAMES = {'flexcart_plant': 'plant', 'flexcart_pd_controller': 'controller',
              'flexcart_recorder': 'recorder'}
GRAPH_PERIOD = 0.02    # s between looks at the graph until every node is in it


def json_line_writer(stream):
    """write(**event) -> one JSON line on `stream`, flushed. Once the reader is gone (the
    launcher ended: a broken pipe) it writes nothing more: the watch's host records on."""
    broken = []

    def write(**event) -> None:
        if broken:
            return
        try:
            stream.write(json.dumps(event) + '\n')
            stream.flush()
        except (OSError, ValueError) as exc:   # EPIPE, or the stream closed
            broken.append(exc)
    return write


class GraphWatch:
    """The plant_progress reader and the node look-ups of the launcher's watch on `node`."""

    def __init__(self, node, write):
        from flexcart_msgs.msg import PlantProgress
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        self.node, self.write = node, write
        self._msg = PlantProgress
        self.qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.progress = node.create_subscription(PlantProgress, 'plant_progress', self.on_progress, self.qos)
        self.namespace = node.get_namespace()
        self.unseen = dict(NODE_NAMES)
        self.following = False
        self.last_look = 0.0

    @property
    def settled(self) -> bool:
        """Every node seen and the plant followed: only progress messages are left to report."""
        return self.following and not self.unseen

    def on_progress(self, msg) -> None:
        self.write(event='progress', sample=int(msg.sample), time=float(msg.time), finished=bool(msg.finished))

    def recorder(self, topics, matched) -> None:
        self.write(event='recorder', topics=list(topics), matched=list(matched))

    def take(self) -> None:
        """Report the progress messages waiting (for a host without an executor)."""
        with self.progress.handle:
            while (got := self.progress.handle.take_message(self._msg, False)) is not None:
                self.on_progress(got[0])

    def look(self) -> None:
        """The plant's progress writer matched, the rig's nodes in the graph (every GRAPH_PERIOD)."""
        if not self.following and self.progress.get_publisher_count() > 0:
            self.following = True
            self.write(event='following')
        if self.unseen and time.monotonic() - self.last_look >= GRAPH_PERIOD:
            self.last_look = time.monotonic()
            for name, ns in self.node.get_node_names_and_namespaces():
                if ns == self.namespace and name in self.unseen:
                    self.write(event='node', name=self.unseen.pop(name))

    def poll(self) -> None:
        self.look()
        self.take()
