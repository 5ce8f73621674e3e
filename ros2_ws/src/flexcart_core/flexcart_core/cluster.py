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
needs its interpreter (~120 MB) plus one task. Results come back per task: for a scan, a compact
lossless form of its maps (pack_scan: one code byte per point, the metrics of the stable points and
the poles of the Routh candidates; ~30 B per point on the seed plant's grid instead of ~130 B),
per-sample arrays for `robust` (one gain pair), and for the design only per gain-pair counts over
the task's samples, in 1-byte integers (the client never holds samples x gains arrays).

Backends:
    SerialBackend()                 tasks one after the other in this process
    DaskBackend.local(n)            a LocalCluster of n worker processes (1 thread each); the
                                    scheduler, workers, nannies and their HTTP endpoints all
                                    listen on 127.0.0.1 (random ports); results gathered straight
                                    from the workers; LOCAL_CLUSTER_CONFIG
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
ROUND_FROM = 16          # scans of this many tasks or more get a multiple of 4 (scan_stride)
SCATTER_BYTES = 32_768       # task arguments at least this large are shipped once, not per task
CONNECT_TIMEOUT_S = 10.0

# The local cluster's settings (its scheduler and nannies run in this process, beside the client):
LOCAL_CLUSTER_CONFIG = {
    # distributed's default MALLOC_TRIM_THRESHOLD_=65536 for workers switches glibc's dynamic
    # mmap threshold off: every numpy temporary > 128 kB is then a fresh mmap (page faults),
    # which cost the core ~50 % more CPU per task than in-process. Keep glibc's default.
    'distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_': None,
    # Housekeeping at a slower pace: idle, the defaults cost this process 4 % of a core and each
    # worker 3 % (the workers' statistical profiler samples every 10 ms, the event-loop tick runs
    # every 20 ms, the memory monitors every 100 ms, the system monitors every 500 ms), on the
    # same cores as the tasks; with these, 1 % and 0.4 %.
    'distributed.worker.profile.enabled': False,
    'distributed.admin.tick.interval': '500ms',
    'distributed.admin.system-monitor.interval': '2s',
    'distributed.worker.memory.monitor-interval': '500ms',
}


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
    """The scan's tasks as index arrays: task b holds b, b + nb, ... (nb = scan_stride)."""
    nb = scan_stride(points, rows)
    return [np.arange(b, points, nb) for b in range(nb)]


def scan_stride(points: int, rows: int = TASK_ROWS) -> int:
    """The number of scan tasks nb: task b holds the flat grid points b, b + nb, b + 2 nb, ...
    (scan_tasks(points, rows)[b], as a slice).

    Tasks of at most `rows` points; from ROUND_FROM tasks on, a multiple of 4 of them: the
    strided tasks cost about the same each, so 2 or 4 workers then get equal shares (41 tasks on
    2 workers would leave one worker idle for the last task's time, ~2.5 %). Not below: every
    strided task marches as long as the grid's slowest point, so the default 401 x 201 scan in 8
    tasks instead of 5 cost 10-15 % more CPU serially (measured), for a scan of half a second
    that nobody distributes."""
    nb = -(-int(points) // max(1, int(rows)))
    return nb if nb < ROUND_FROM else 4 * -(-nb // 4)


# ------------------------------------------------------------------------------------------
# Scan tasks: the worker builds its own gain pairs from the grid axes and returns only what the
# maps need, compactly; the client assembles the maps with one strided copy per field and task.
# ------------------------------------------------------------------------------------------

SCAN_METRICS = ('settling_time', 'overshoot', 'damping_ratio', 'sse')
_NAN_BITS = np.array(np.nan).view(np.uint64)          # the maps' fill value: np.full(..., np.nan)
HAS_METRICS, HAS_ROOTS, STABLE, FEASIBLE = 1, 2, 4, 8  # bits of a scan task's per-point code


def scan_task(plant_num, plant_den, kp_values, kd_values, start: int, stride: int, tau: float, form: str,
              settling_band: float = 0.02, pack: bool = True) -> dict:
    """One task of a scan: the flat grid points start, start + stride, ... (point i * Nkd + j is
    (kp_values[i], kd_values[j]), as meshgrid(indexing='ij').ravel()), packed by pack_scan for the
    trip back from a worker (pack=False in process: packing and filling cost ~2 % of a serial scan).

    The gain pairs are built here from the two axes (a few kB), not sent (16 B per point)."""
    from .scan import scan_block
    nkd = kd_values.size
    ix = np.arange(start, kp_values.size * nkd, stride)
    block = scan_block(plant_num, plant_den, kp_values[ix // nkd], kd_values[ix % nkd], tau, form, settling_band)
    return pack_scan(block) if pack else block


def pack_scan(out: dict) -> dict:
    """scan_block's full per-point arrays, losslessly compacted (~30 B per point instead of ~130 B
    on the seed plant's default grid: the poles and metrics only where they are not the fill value).

    code (m,) uint8: HAS_METRICS | HAS_ROOTS | STABLE | FEASIBLE bits per point;
    data: one contiguous float64 array, the 4 SCAN_METRICS of the HAS_METRICS points (row-major),
    then the (re, im) of the order poles of the HAS_ROOTS points. A point without HAS_METRICS has
    the fill value (NaN, bit for bit) in all four maps; one without HAS_ROOTS has NaN + 0j poles
    (the rows that the Routh test rules out). Exact: unpack_scan gives back the very bits."""
    metrics = np.stack([np.asarray(out[k], float) for k in SCAN_METRICS], axis=1)
    has_m = np.any(metrics.view(np.uint64) != _NAN_BITS, axis=1)
    roots = np.asarray(out['roots'], complex)
    rbits = roots.view(np.float64).view(np.uint64)
    has_r = np.any(rbits[:, 0::2] != _NAN_BITS, axis=1) | np.any(rbits[:, 1::2] != 0, axis=1)
    code = (has_m * HAS_METRICS | has_r * HAS_ROOTS | out['stable'] * STABLE
            | out['feasible'] * FEASIBLE).astype(np.uint8)
    data = np.concatenate([metrics[has_m].ravel(), roots[has_r].view(np.float64).ravel()])
    return {'code': code, 'data': data, 'order': int(roots.shape[1]), 'fallback_count': out['fallback_count'],
            'eig_rows': out['eig_rows'], 'timings': out['timings']}


class ScanMaps:
    """The flat maps (points,) and poles (points, order) assembled from the packed tasks as they
    arrive (add(b, part) for task b, which holds the points b::stride): the fill value first,
    then each task's values in place, one strided copy per field."""

    def __init__(self, points: int, stride: int):
        self.points, self.stride = int(points), int(stride)
        self.maps = None

    def add(self, b: int, part: dict) -> None:
        """Task b's result: packed (pack_scan) or scan_block's full arrays (a task run in process)."""
        packed = 'code' in part
        if self.maps is None:
            order = part['order'] if packed else np.asarray(part['roots']).shape[1]
            m = {k: np.full(self.points, np.nan) for k in SCAN_METRICS}
            m.update(roots=np.full((self.points, order), np.nan + 0j),
                     stable=np.zeros(self.points, bool), feasible=np.zeros(self.points, bool))
            self.maps = m
        m = self.maps
        sl = slice(b, self.points, self.stride)
        if not packed:
            for name in SCAN_METRICS + ('roots', 'stable', 'feasible'):
                m[name][sl] = part[name]
            return
        code, data = part['code'], part['data']
        m['stable'][sl] = (code & STABLE) != 0
        m['feasible'][sl] = (code & FEASIBLE) != 0
        has_m = (code & HAS_METRICS) != 0
        has_r = (code & HAS_ROOTS) != 0
        k = int(np.count_nonzero(has_m))
        if k:
            vals = data[:4 * k].reshape(k, 4)
            for c, name in enumerate(SCAN_METRICS):
                m[name][sl][has_m] = vals[:, c]
        if has_r.any():
            m['roots'][sl][has_r] = data[4 * k:].view(complex).reshape(-1, part['order'])


def unpack_scan(parts: list, points: int) -> dict:
    """The flat maps from all the packed tasks at once (see ScanMaps)."""
    maps = ScanMaps(points, len(parts))
    for b, part in enumerate(parts):
        maps.add(b, part)
    return maps.maps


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
    in_process = True          # results need no packing for a trip

    def map(self, fn, tasks, *, progress: Progress | None = None, on_result=None) -> list:
        out = []
        for i, args in enumerate(tasks):
            out.append(fn(*args))
            if progress is not None:
                progress.update()
            if on_result is not None:
                on_result(i, out[i])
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
        import signal
        import threading
        # SIGINT ignored while the cluster spawns its workers: they inherit it ignored (across
        # exec), and then neither Python nor asyncio installs a KeyboardInterrupt handler in them.
        # A Ctrl-C, which the terminal sends to the whole process group, so ends this process
        # alone, which closes the cluster: each worker printed a KeyboardInterrupt traceback
        # before. (A blocked mask does not carry: distributed's threads start with none.) The cost:
        # a Ctrl-C during the cluster's start-up, a second or two, is not seen.
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            import dask
            from distributed import Client, LocalCluster
            kw = dict(n_workers=int(n_workers), threads_per_worker=1, processes=True, host='127.0.0.1',
                      scheduler_port=0, dashboard_address='127.0.0.1:0', silence_logs=logging.ERROR)
            kw.update(cluster_kwargs)
            with dask.config.set(LOCAL_CLUSTER_CONFIG):
                cluster = LocalCluster(**kw)
            try:
                # Results come straight from the worker that holds them, not relayed by the scheduler
                # (which runs in this process: a relay would handle every byte three times here).
                client = Client(cluster, set_as_default=False, direct_to_workers=True)
            except Exception:
                cluster.close()
                raise
        finally:
            if main:
                signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)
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
        from distributed import Client
        # After the import: distributed configures its loggers when it is imported.
        for name in ('distributed.client', 'distributed.comm', 'distributed.core'):
            logging.getLogger(name).setLevel(logging.CRITICAL)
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

        futures: list = []
        out: list = []
        try:
            tasks = [tuple(ship(a) for a in args) for args in tasks]
            futures = self.client.map(fn, *zip(*tasks), pure=False) if tasks else []
            index = {id(f): i for i, f in enumerate(futures)}
            out = [None] * len(futures)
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
                    on_result(i, out[i])
        except BaseException as exc:          # FutureCancelledError is an asyncio.CancelledError
            if not _lost_cluster(exc):
                raise
            from .errors import FlexcartError
            raise FlexcartError(f'the Dask cluster was lost mid-run ({type(exc).__name__}: '
                                f'{str(exc).splitlines()[0] if str(exc) else "no detail"})') from None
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


def _lost_cluster(exc: BaseException) -> bool:
    """The scheduler went away (killed, its host down): the client closed, futures cancelled with
    'scheduler-connection-lost', a comm closed. A task's own exception is not one of them."""
    import asyncio
    from distributed.client import ClosedClientError, FutureCancelledError
    from distributed.comm.core import CommClosedError
    return isinstance(exc, (FutureCancelledError, CommClosedError, ClosedClientError, asyncio.CancelledError))


def _completed(client, futures):
    """The futures as they finish (distributed.as_completed bound to `client`)."""
    from distributed import as_completed
    with client.as_current():
        it = as_completed(futures)
    for fut in it:
        yield fut
