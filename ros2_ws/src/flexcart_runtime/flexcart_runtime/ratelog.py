"""Rate-limited logging of refused input (both nodes; plain Python, no ROS import).

A node that refuses a message says so at once (one WARN naming the kind and the reason), then at
most one summary WARN per `period` seconds per kind while refusals go on ("N more ... in the last
T s, M in total; latest: ..."). Valid messages in between do not reset anything: a stream of
refused messages interleaved with valid ones (NaN every other command) gives one line per period,
not one WARN and one INFO per message.
"""
from __future__ import annotations

import time

LOG_PERIOD = 2.0    # s between summary lines of one kind of refusal
SHOWN_CHARACTERS = 48   # of a name a sender chose (a frame_id), in a log line


def shown(name: str, limit: int = SHOWN_CHARACTERS) -> str:
    """repr(name), its start only when it is long: a sender's frame_id is untrusted, and a 1 MB
    one made a 1 MB log line."""
    if len(name) <= limit:
        return repr(name)
    return f'{name[:limit]!r}... ({len(name)} characters)'


class RateLimitedLog:
    def __init__(self, logger, period: float = LOG_PERIOD, clock=time.monotonic):
        self._logger = logger
        self.period = float(period)
        self._clock = clock
        self.counts: dict[str, int] = {}        # kind -> refused so far
        self._last: dict[str, float] = {}       # kind -> time of its last line
        self._pending: dict[str, int] = {}      # kind -> refused since its last line
        self.lines = 0                          # lines written (tests, diagnostics)
        self.latest = None                      # (kind, detail) of the latest refusal

    def refuse(self, kind: str, detail: str) -> int:
        """Count one refusal of `kind` (e.g. 'MotorCommand beyond the D/A range'); log if due.
        Returns the count of that kind so far."""
        n = self.counts.get(kind, 0) + 1
        self.counts[kind] = n
        self.latest = (kind, detail)
        now = self._clock()
        last = self._last.get(kind)
        if last is None:
            self._warn(f'refused {kind}: {detail} (further ones summarised every {self.period:g} s)')
            self._last[kind] = now
            self._pending[kind] = 0
        else:
            self._pending[kind] += 1
            if now - last >= self.period:
                self._warn(f'refused {self._pending[kind]} more {kind} in the last {now - last:.1f} s '
                           f'({n} in total); latest: {detail}')
                self._last[kind] = now
                self._pending[kind] = 0
        return n

    def total(self) -> int:
        return sum(self.counts.values())

    def _warn(self, text: str) -> None:
        self.lines += 1
        self._logger.warning(text)
