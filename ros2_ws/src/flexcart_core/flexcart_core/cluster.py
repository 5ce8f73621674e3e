"""Where the batched core runs: in this process (serial) or on a Dask distributed cluster.

The scan, the Monte Carlo (robust) and the design split their rows into the same tasks
whatever the backend: a task is a block of (samples x gain pairs), or a block of grid points
for a one-plant scan, of at most TASK_ROWS closed loops. The task partition depends only on the
problem size (never on the number of workers), and every task is the same pure numpy function
of its inputs, so a run on N workers is bit for bit the run in one process with the same seed.

Memory bound: a task holds at most TASK_ROWS = 20,000 loops; the core's work arrays peak at
about 6 kB per loop for the rig's 6th-order loop (companion matrices, complex residue and
exponential terms, the march's compacted copies), so one task needs < 150 MB (measured peak
~70 MB, bench/bench_robust.py). Workers run one thread each (one task at a time), so a worker
needs its interpreter (~120 MB) plus one task. Results come back per task: full maps for a scan
(~100 B per point), per-sample arrays for `robust` (one gain pair), and for the design only per
gain-pair counts over the task's samples (the client never holds samples x gains arrays).

Backends:
    SerialBackend()                 tasks one after the other in this process
    DaskBackend.local(n)            a LocalCluster of n worker processes (1 thread each); the
                                    scheduler, workers, nannies and their HTTP endpoints all
                                    listen on 127.0.0.1 (random ports)
    DaskBackend.connect(address)    an existing cluster (`dask scheduler` + `dask worker`);
                                    its workers must import flexcart_tools (the flexcart env)
A worker lost mid-run (killed, out of memory) is the engine's business: the scheduler
re-runs its tasks on the other (or a restarted) worker; the tasks are pure, so the result is
unchanged.
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np

TASK_ROWS = 20_000
SCATTER_BYTES = 32_768       # task arguments at least this large are shipped once, not per task
CONNECT_TIMEOUT_S = 10.0


def blocks(n: int, size: int) -> list[tuple[int, int]]:
    """[(start, stop)] covering range(n) in pieces of `size` (the last may be shorter)."""
    size = max(1, int(size))
    return [(a, min(n, a + size)) for a in range(0, n, size)]


def strided(n: int, size: int) -> list:
    """Index arrays of at most `size` covering range(n): block b holds b, b + nb, b + 2 nb, ...

    Strided, not contiguous: on a gain grid the costly stable region is a band of Kp, and
    contiguous blocks would put it all in a few tasks; interleaved blocks cost about the same
    each, so the workers finish together."""
    size = max(1, int(size))
    nb = max(1, -(-n // size))
    return [np.arange(b, n, nb) for b in range(nb)]


def tile(samples: int, gains: int, rows: int = TASK_ROWS) -> list:
    """(sample block (start, stop), gain index array) tiles of at most `rows` loops each: all the
    gain pairs of as many samples as fit, or, when one sample's gains exceed `rows`, strided gain
    blocks of one sample (see strided)."""
    rows = max(1, int(rows))
    if gains > rows:
        gblocks = strided(gains, rows)
        return [((s, s + 1), g) for s in range(samples) for g in gblocks]
    per = max(1, rows // max(gains, 1))
    every = np.arange(gains)
    return [(s, every) for s in blocks(samples, per)]


def scan_tasks(points: int, rows: int = TASK_ROWS) -> list:
    """Strided index blocks of at most `rows` grid points covering range(points)."""
    return strided(points, rows)


class Progress:
    """Tasks done / total, rate and time left, on stderr; silent when disabled.

    On a terminal one line is redrawn; otherwise a line every ~10 % (and the last). Nothing
    before `delay` seconds have passed (short runs stay quiet)."""

    def __init__(self, total: int, label: str, enabled: bool = True, stream=None, delay: float = 1.0):
        self.total, self.label, self.enabled = int(total), label, bool(enabled) and total > 0
        self.delay = delay           # s: runs shorter than this print nothing
        self.stream = stream if stream is not None else sys.stderr
        self.done = 0
        self.t0 = time.monotonic()
        self._last_decile = -1
        self._tty = bool(getattr(self.stream, 'isatty', lambda: False)())

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled:
            return
        elapsed = time.monotonic() - self.t0
        if elapsed < self.delay:
            return
        rate = self.done / elapsed if elapsed > 0 else math.inf
        left = (self.total - self.done) / rate if rate > 0 and math.isfinite(rate) else 0.0
        width = 24
        fill = int(width * self.done / self.total)
        line = (f'{self.label} [{"#" * fill}{"." * (width - fill)}] {self.done}/{self.total} tasks, '
                f'{rate:.2f} tasks/s, {_fmt_time(left)} left')
        last = self.done >= self.total
        if self._tty:
            self.stream.write('\r' + line + ('\n' if last else ''))
        else:
            decile = int(10 * self.done / self.total)
            if decile == self._last_decile and not last:
                return
            self._last_decile = decile
            self.stream.write(line + '\n')
        self.stream.flush()


def _fmt_time(seconds: float) -> str:
    if seconds < 60:
        return f'{seconds:.0f} s'
    if seconds < 3600:
        return f'{seconds // 60:.0f} min {seconds % 60:02.0f} s'
    return f'{seconds // 3600:.0f} h {(seconds % 3600) // 60:02.0f} min'


class SerialBackend:
    """The tasks in this process, in order."""
    name = 'serial'
    workers = 1

    def map(self, fn, tasks, *, progress: Progress | None = None, on_result=None) -> list:
        out = []
        for i, args in enumerate(tasks):
            out.append(fn(*args))
            if progress is not None:
                progress.update()
            if on_result is not None:
                on_result(i)
        return out

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class DaskBackend:
    """The tasks on a Dask distributed cluster; results gathered in task order."""
    name = 'dask'

    def __init__(self, client, cluster=None):
        self.client, self.cluster = client, cluster

    @property
    def workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1).get('workers', {})) if self.client else 0

    @classmethod
    def local(cls, n_workers: int, **cluster_kwargs) -> 'DaskBackend':
        """A LocalCluster of n_workers processes with one thread each, all on 127.0.0.1."""
        import logging

        from distributed import Client, LocalCluster
        kw = dict(n_workers=int(n_workers), threads_per_worker=1, processes=True, host='127.0.0.1',
                  scheduler_port=0, dashboard_address='127.0.0.1:0', silence_logs=logging.ERROR)
        kw.update(cluster_kwargs)
        import dask
        # distributed's default MALLOC_TRIM_THRESHOLD_=65536 for workers switches glibc's dynamic
        # mmap threshold off: every numpy temporary > 128 kB is then a fresh mmap (page faults),
        # which cost the core ~50 % more CPU per task than in-process. Keep glibc's default.
        with dask.config.set({'distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_': None}):
            cluster = LocalCluster(**kw)
        try:
            client = Client(cluster, set_as_default=False)
        except Exception:
            cluster.close()
            raise
        return cls(client, cluster)

    @classmethod
    def connect(cls, address: str, timeout: float | None = None) -> 'DaskBackend':
        """The existing cluster whose scheduler listens at `address` (e.g. tcp://10.0.0.5:8786).

        Raises FlexcartError (one line) if it cannot be reached within `timeout` seconds or has
        no workers. Default timeout: FLEXCART_SCHEDULER_TIMEOUT (s) or CONNECT_TIMEOUT_S."""
        import logging
        import os

        from .errors import FlexcartError
        if timeout is None:
            try:
                timeout = float(os.environ.get('FLEXCART_SCHEDULER_TIMEOUT', CONNECT_TIMEOUT_S))
            except ValueError:
                timeout = CONNECT_TIMEOUT_S
        for name in ('distributed.client', 'distributed.comm', 'distributed.core'):
            logging.getLogger(name).setLevel(logging.CRITICAL)
        from distributed import Client
        try:
            client = Client(address, timeout=f'{timeout}s', set_as_default=False)
        except Exception as exc:     # OSError/TimeoutError (unreachable), ValueError (malformed)
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise FlexcartError(f'--scheduler {address}: cannot connect to a Dask scheduler ({msg})') from None
        try:
            client.wait_for_workers(1, timeout=timeout)
        except Exception:
            client.close()
            raise FlexcartError(f'--scheduler {address}: the scheduler has no workers '
                                f'(none joined within {timeout:g} s)') from None
        return cls(client)

    def map(self, fn, tasks, *, progress: Progress | None = None, on_result=None) -> list:
        tasks = list(tasks)
        # Large arrays go to the cluster once each, as the result of a task that returns them, not
        # once per task that uses them: the Monte Carlo's gain blocks are shared by every sample's
        # tasks (the same array objects). A task (not scatter) keeps them recomputable when the
        # worker holding them is lost.
        scattered: dict = {}

        def ship(arg):
            if isinstance(arg, np.ndarray) and arg.nbytes >= SCATTER_BYTES:
                if id(arg) not in scattered:
                    scattered[id(arg)] = (arg, self.client.submit(_identity, arg, pure=False))
                return scattered[id(arg)][1]
            return arg

        tasks = [tuple(ship(a) for a in args) for args in tasks]
        futures = self.client.map(fn, *zip(*tasks), pure=False) if tasks else []
        index = {id(f): i for i, f in enumerate(futures)}
        out: list = [None] * len(futures)
        try:
            for fut in _completed(self.client, futures):
                i = index[id(fut)]
                try:
                    out[i] = fut.result()
                except ImportError as exc:
                    from .errors import FlexcartError
                    raise FlexcartError(f'a Dask worker cannot import the flexcart core ({exc}); start the '
                                        'workers in the flexcart env: eval "$(tools/flexcart env)"') from None
                if progress is not None:
                    progress.update()
                if on_result is not None:
                    on_result(i)
        finally:
            for f in futures:
                f.release()
            for _, fut in scattered.values():
                fut.release()
        return out

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.cluster is not None:
            self.cluster.close()
            self.cluster = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _identity(x):
    return x


def _completed(client, futures):
    """The futures as they finish (distributed.as_completed bound to `client`)."""
    from distributed import as_completed
    with client.as_current():
        it = as_completed(futures)
    for fut in it:
        yield fut


def backend_from_args(args):
    """SerialBackend, or a DaskBackend from --workers N / --scheduler ADDRESS."""
    from .errors import FlexcartError
    workers = getattr(args, 'workers', None)
    scheduler = getattr(args, 'scheduler', None)
    if workers is not None and scheduler:
        raise FlexcartError('--workers (a local cluster) and --scheduler (an existing one) exclude each other')
    if scheduler:
        return DaskBackend.connect(scheduler)
    if workers is None or workers == 0:
        return SerialBackend()
    if workers < 0 or workers > 512:
        raise FlexcartError(f'--workers must be between 0 (serial) and 512, got {workers}')
    try:
        return DaskBackend.local(workers)
    except Exception as exc:
        raise FlexcartError(f'--workers {workers}: cannot start a local Dask cluster: {exc}') from None


def add_backend_args(parser) -> None:
    g = parser.add_argument_group('distributed run (Dask)')
    g.add_argument('--workers', type=int, metavar='N', default=None,
                   help='run the tasks on a local cluster of N worker processes (bound to 127.0.0.1); '
                        'default: serial in this process')
    g.add_argument('--scheduler', metavar='ADDRESS', default=None,
                   help='run on an existing Dask cluster, e.g. tcp://10.0.0.5:8786 (its workers need the flexcart env)')
    g.add_argument('--no-progress', action='store_true', help='no progress bar on stderr (also quiet under --json)')


def progress_from_args(args, total: int, label: str) -> Progress:
    """The bar on stderr, quiet under --json / --no-progress. FLEXCART_PROGRESS_DELAY (s, default
    1) is how long a run must last before the bar shows."""
    import os
    try:
        delay = float(os.environ.get('FLEXCART_PROGRESS_DELAY', '1'))
    except ValueError:
        delay = 1.0
    return Progress(total, label, enabled=not (getattr(args, 'json', False) or getattr(args, 'no_progress', False)),
                    delay=delay)
