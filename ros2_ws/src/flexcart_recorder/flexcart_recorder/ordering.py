"""The ordering stage between the recorder's takes and the bag: messages in stamp order, each once.

Bag timestamps are the messages' header stamps (/clock: its time), not arrival times, so two
identical lockstep runs record identical bags. The recorder takes in batches, topic by topic, so
arrivals are not in stamp order; the stage holds messages back until every active topic has
passed their stamp (at most `HOLD` s) and writes them sorted.
"""
from __future__ import annotations

import bisect
import math

from .msgdefs import stamp_ns

HOLD = 0.2              # s a message may wait for the other topics before it is written anyway
HARD_HOLD = 1.0         # s a message waits at most when the recorder is behind its queues
DEDUP_WINDOW = 2.0      # s the keys of written messages are remembered (duplicate copies)


class Orderer:
    """Holds taken messages back until every active topic has passed their stamp (at most HOLD s),
    writes each message once (a reliable writer's arrive on both subscriptions), sorted by stamp.

    A subscription is active while it received something in the last HOLD s; the watermark is
    the least of the active subscriptions' latest stamps as they were when the round of takes
    began (begin_round), not after it: the queues are taken one after another, and a topic taken
    early in a round can still get an older message sent after its take but before a later
    topic's (the plant sends a tick's encoder sample, then the one between ticks, 1 ms older;
    judged by the stamps after the round, the newer one was written first in about half of the
    recorded 2 s lockstep runs). The next round takes it. A message taken at least HOLD before
    the start of the last complete pass over the queues is written anyway (a stalled topic holds
    nothing up for longer; HARD_HOLD bounds the wait in any case). A message of a reliable writer taken on both subscriptions
    of a topic is written once (the second copy is dropped).
    """

    def __init__(self, writer, publishers):
        self.writer = writer
        self.publishers = publishers        # topic name -> {gid: qos dict} of the publishers now
        self.pending = []                   # (stamp, n, topic name, raw, key, arrival)
        self.n = 0
        self.latest = {}                    # subscription -> (latest stamp, arrival time)
        self.round_start = {}               # subscription -> its latest stamp when this round began
        self.first_qos = {}                 # topic -> its publishers' QoS when its first message was taken
        self.seen: dict[tuple, float] = {}  # keys of messages written -> when
        self.last_written = None
        self.late = 0                       # written with a stamp before one already written
        self.duplicates = 0
        self.msgtypes = {}
        self.caught_up = 0.0                # start of the last completed take of every queue
        self.dedup_topics: set[str] = set()  # topics subscribed twice (a best-effort writer)

    _last_time = 0
    SANE_AHEAD_NS = 60 * 10**9

    def begin_round(self) -> None:
        """A round of takes (every queue once) begins: what the watermark may vouch for is fixed."""
        self.round_start = {sub: latest for sub, (latest, _) in self.latest.items()}

    def add(self, sub: int, topic: str, raw: bytes, info: dict, now: float) -> None:
        self.add_many(sub, topic, [(raw, info)], now)

    def add_many(self, sub: int, topic: str, taken, now: float) -> None:
        """What one take of subscription `sub` (of `topic`) got: (raw, message info) pairs, in
        the order taken, taken at `now`. One call per take, not per message: this runs for every
        message recorded (the recorder's poll was ~40 % of a composed run's profile).

        The bag timestamp of a message is its header stamp, unless that is negative or more than
        a minute off the last one, ahead or behind (a forged or broken stamp, issue 13; a by-hand
        publisher's 0): then the last bag time, so the bag's start and end stay those of the run.
        The payload is kept as sent."""
        if topic not in self.writer.topics and topic not in self.first_qos:
            # The publishers' QoS at the topic's first message taken, while its writer is surely
            # there: released a round later, the last messages of a run were written after their
            # writers had gone, with no QoS to record. (The channel itself is registered when its
            # first message is written, so that its record is in that message's chunk.)
            self.first_qos[topic] = self.publishers(topic, 0.5)
        pending, n = self.pending, self.n
        last_time, ahead = self._last_time, self.SANE_AHEAD_NS
        prev = self.latest.get(sub)
        latest = prev[0] if prev else None
        dedup = topic in self.dedup_topics
        for raw, info in taken:
            stamp = stamp_ns(raw)
            if stamp < 0 or (last_time and not last_time - ahead <= stamp <= last_time + ahead):
                stamp = last_time
            elif stamp > last_time:
                last_time = stamp
            key = ((topic, info.get('source_timestamp'), info.get('publication_sequence_number'), raw)
                   if dedup else None)
            pending.append((stamp, n, topic, raw, key, now))
            n += 1
            if latest is None or stamp > latest:
                latest = stamp
        self.n, self._last_time = n, last_time
        if latest is not None:
            self.latest[sub] = (latest, now)

    def _qos_at_release(self, topic: str) -> dict:
        # Looked up at the first message (add); looked up again if that found no writer, but
        # without waiting once more: it has waited already, and its writers may be gone.
        if topic in self.first_qos:
            return self.first_qos.pop(topic) or self.publishers(topic, 0.0)
        return self.publishers(topic, 0.5)

    def release(self, now: float, final: bool = False) -> int:
        if not self.pending:
            return 0
        # By (stamp, n): n is unique, so the tuples themselves sort in that order, compared in C
        # (a key function was ~65 % of a release: called for every held message, ~5 per written).
        self.pending.sort()
        if final:
            cut = len(self.pending)
        else:
            active = [self.round_start.get(sub, -math.inf) for sub, (_, t) in self.latest.items() if now - t < HOLD]
            watermark = min(active) if active else math.inf
            # Waited HOLD since it was taken, and the queues have been emptied since: the other
            # topics have nothing older on the way (a recorder behind its queues waits).
            horizon = max(min(now, self.caught_up) - HOLD, now - HARD_HOLD)
            old = [p[0] for p in self.pending if p[5] <= horizon]
            limit = max([watermark] + old) if old else watermark
            cut = bisect.bisect_right(self.pending, (limit, math.inf))   # every stamp <= limit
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
                t = w.topic(topic, self.msgtypes[topic], self._qos_at_release(topic))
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
