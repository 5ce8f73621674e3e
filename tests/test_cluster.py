"""The distributed backend (issue 15) on a local Dask cluster bound to 127.0.0.1: results bit for
bit equal to the serial run, a worker killed mid-run, a bad scheduler address, the progress bar."""
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flexcart_core import model
from flexcart_core.params import load_params
from flexcart_core import cluster
from flexcart_core.cluster import DaskBackend, Progress, SerialBackend, tile
from flexcart_core.robust import design_gains, evaluate_gains, robust_shares, sample_plants
from flexcart_core.scan import scan_gain_plane

pytest.importorskip('distributed')
ROOT = Path(__file__).resolve().parents[1]
FLEXCART = [sys.executable, '-m', 'flexcart_tools.cli']
SEED_NUM, SEED_DEN = np.array(model.SEED_G1_NUM, float), np.array(model.SEED_G1_DEN, float)


def same(a, b) -> bool:
    """Bit for bit (NaN payloads included)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.fixture(scope='module')
def dask2():
    backend = DaskBackend.local(2)
    yield backend
    backend.close()


@pytest.fixture
def small_tasks(monkeypatch):
    """More, smaller tasks than the default, so two workers share even a small problem."""
    monkeypatch.setattr(cluster, 'TASK_ROWS', 1500)


def test_the_local_cluster_is_on_loopback(dask2):
    info = dask2.client.scheduler_info(n_workers=-1)
    assert info['address'].startswith('tcp://127.0.0.1:')
    assert len(info['workers']) == 2
    assert all(addr.startswith('tcp://127.0.0.1:') for addr in info['workers'])
    # Every listening socket of this process and its children (scheduler, nannies, workers,
    # their HTTP endpoints) is on loopback.
    psutil = pytest.importorskip('psutil')
    me = psutil.Process()
    listening = [c.laddr for p in [me] + me.children(recursive=True) for c in p.net_connections(kind='inet')
                 if c.status == psutil.CONN_LISTEN]
    assert len(listening) >= 4
    assert all(a.ip == '127.0.0.1' for a in listening), listening


def test_tiles_cover_every_row_once_within_the_bound():
    for samples, gains, rows in [(7, 5, 12), (3, 40, 12), (3, 80601, 20000), (5, 1, 2)]:
        seen = np.zeros((samples, gains), int)
        for (s0, s1), g in tile(samples, gains, rows):
            assert (s1 - s0) * g.size <= max(rows, 1)
            seen[s0:s1, g] += 1
        assert np.all(seen == 1)


SCAN_FIELDS = ('stable', 'settling_time', 'overshoot', 'damping_ratio', 'sse', 'feasible')


def test_a_compact_scan_is_the_full_maps_of_the_same_tasks(monkeypatch):
    """The scan's tasks build their gain pairs from the axes and send back compact results; the
    maps must be, bit for bit, those of scan_block on meshgrid's points of the same strided
    blocks. The grid crosses the stability boundary (a candidate row that is not stable) and has
    tau = 0 and a normal tau."""
    from flexcart_core.scan import scan_block
    monkeypatch.setattr(cluster, 'TASK_ROWS', 200)
    unstable_candidates = 0
    for kp, kd, tau in [(np.linspace(38.9, 39.1, 31), np.linspace(-6.81, -6.79, 23), 0.005),
                        (np.linspace(-50, 150, 57), np.linspace(-8, 10, 41), 0.0)]:
        res = scan_gain_plane(SEED_NUM, SEED_DEN, kp, kd, tau=tau)
        KP, KD = [g.ravel() for g in np.meshgrid(kp, kd, indexing='ij')]
        ref = {k: np.full(KP.size, np.nan) for k in ('settling_time', 'overshoot', 'damping_ratio', 'sse')}
        ref.update(stable=np.zeros(KP.size, bool), feasible=np.zeros(KP.size, bool))
        index = cluster.scan_tasks(KP.size, cluster.TASK_ROWS)
        assert len(index) == cluster.scan_stride(KP.size, cluster.TASK_ROWS) > 1
        for ix in index:
            part = scan_block(SEED_NUM, SEED_DEN, KP[ix], KD[ix], tau, 'filtered-derivative')
            ref.setdefault('roots', np.full((KP.size, part['roots'].shape[1]), np.nan + 0j))
            for k in ref:
                ref[k][ix] = part[k]
        shape = (kp.size, kd.size)
        for k in SCAN_FIELDS:
            assert same(getattr(res, k), ref[k].reshape(shape)), k
        assert same(res.poles, ref['roots'].reshape(shape + (-1,)))
        candidates = np.isfinite(res.poles.real).all(axis=-1)
        assert res.stable.any() and not candidates.all()
        unstable_candidates += int((candidates & ~res.stable).sum())
    assert unstable_candidates >= 1        # poles sent for a point without metrics


def test_pack_scan_is_lossless_whatever_the_values():
    """pack_scan keeps every bit, also values that the core does not produce today (a NaN with a
    payload or a sign at an unstable point, poles NaN + 1j, a feasible flag without stability)."""
    rng = np.random.default_rng(1)
    m, n = 200, 6
    out = {k: np.where(rng.random(m) < 0.5, rng.normal(size=m), np.nan)
           for k in ('settling_time', 'overshoot', 'damping_ratio', 'sse')}
    for k in out:
        out[k][3:6] = np.nan           # rows 3-5: only the odd value below differs from the fill
    out['sse'][3] = -np.nan
    out['overshoot'][4] = np.frombuffer(np.uint64(0x7ff8000000000123).tobytes(), float)[0]
    out['damping_ratio'][5] = -0.0
    roots = np.full((m, n), np.nan + 0j)
    rows = rng.random(m) < 0.3
    roots[rows] = rng.normal(size=(rows.sum(), n)) + 1j * rng.normal(size=(rows.sum(), n))
    roots[7] = np.nan + 0j
    roots[7, 2] = complex(np.nan, 1.0)
    out.update(roots=roots, stable=rng.random(m) < 0.4, feasible=rng.random(m) < 0.2, fallback_count=0,
               eig_rows=int(rows.sum()), timings={})
    packed = cluster.pack_scan(out)
    assert packed['code'].dtype == np.uint8 and packed['data'].dtype == np.float64
    back = cluster.unpack_scan([packed], m)
    for k in ('settling_time', 'overshoot', 'damping_ratio', 'sse', 'roots', 'stable', 'feasible'):
        assert same(back[k], out[k]), k
    # and interleaved: 3 tasks holding the points b::3
    parts = [cluster.pack_scan(dict(out, **{k: out[k][b::3] for k in ('settling_time', 'overshoot', 'damping_ratio',
                                                                       'sse', 'roots', 'stable', 'feasible')}))
             for b in range(3)]
    back = cluster.unpack_scan(parts, m)
    for k in ('settling_time', 'overshoot', 'damping_ratio', 'sse', 'roots', 'stable', 'feasible'):
        assert same(back[k], out[k]), k


def test_scan_on_two_workers_is_bit_identical_to_serial(dask2, small_tasks):
    kp = np.linspace(-50, 150, 81)
    kd = np.linspace(-8, 10, 61)
    a = scan_gain_plane(SEED_NUM, SEED_DEN, kp, kd)
    b = scan_gain_plane(SEED_NUM, SEED_DEN, kp, kd, backend=dask2)
    assert 0 < a.stable_count < a.stable.size
    for name in ('stable', 'settling_time', 'overshoot', 'damping_ratio', 'sse', 'feasible', 'poles'):
        assert same(getattr(a, name), getattr(b, name)), name


def test_monte_carlo_and_design_on_two_workers_are_bit_identical(dask2, small_tasks):
    params = load_params()
    plants = sample_plants(params, 40, seed=3)
    kp = np.linspace(5, 120, 30)
    kd = np.linspace(-2, 6, 30)
    KP, KD = [g.ravel() for g in np.meshgrid(kp, kd, indexing='ij')]
    m1 = evaluate_gains(plants, KP, KD)
    m2 = evaluate_gains(plants, KP, KD, backend=dask2)
    for k in ('stable', 'settling_time', 'overshoot', 'sse', 'feasible'):
        assert same(m1[k], m2[k]), k
    s1 = robust_shares(plants, KP, KD)
    s2 = robust_shares(plants, KP, KD, backend=dask2)
    for k in ('stable', 'settling', 'overshoot', 'sse', 'all'):
        assert same(s1[k], s2[k]), k
    # the reduced path counts exactly what the full arrays hold
    assert same(s1['counts']['stable'], m1['stable'].sum(axis=0))
    assert same(s1['counts']['all'], m1['feasible'].sum(axis=0))
    assert 0 < s1['counts']['all'].sum() < s1['counts']['stable'].sum()
    num, den = model.g1_coefficients(params)
    d1 = design_gains(num, den, params, np.linspace(0, 150, 31), np.linspace(-4, 8, 25), samples=30, seed=5)
    d2 = design_gains(num, den, params, np.linspace(0, 150, 31), np.linspace(-4, 8, 25), samples=30, seed=5,
                      backend=dask2)
    assert d1.kp is not None and (d1.kp, d1.kd, d1.best_share) == (d2.kp, d2.kd, d2.best_share)
    assert same(d1.share, d2.share)


class _KillOneWorker(Progress):
    """A progress sink that, at the first finished task, SIGKILLs a worker that has tasks in hand."""

    def __init__(self, backend, total):
        super().__init__(total, 'test', enabled=False)
        self.backend = backend
        self.killed = None
        self.pids = backend.client.run(os.getpid)

    def update(self, n: int = 1) -> None:
        super().update(n)
        if self.killed is None:
            processing = self.backend.client.processing()
            busy = [w for w, keys in processing.items() if keys and w in self.pids]
            assert busy, 'no worker has a task in hand: the kill would test nothing'
            self.killed = (busy[0], len(processing[busy[0]]), self.done)
            os.kill(self.pids[busy[0]], signal.SIGKILL)


def test_a_worker_killed_mid_run_is_rerun_and_the_result_is_unchanged(dask2, monkeypatch):
    monkeypatch.setattr(cluster, 'TASK_ROWS', 8000)
    params = load_params()
    plants = sample_plants(params, 40, seed=9)
    KP, KD = [g.ravel() for g in np.meshgrid(np.linspace(5, 120, 80), np.linspace(-2, 6, 50), indexing='ij')]
    serial = evaluate_gains(plants, KP, KD)
    total = len(tile(plants.count, KP.size, cluster.TASK_ROWS))
    assert total >= 10
    killer = _KillOneWorker(dask2, total)
    dist = evaluate_gains(plants, KP, KD, backend=dask2, progress=killer)
    lost, in_hand, done_at_kill = killer.killed
    assert in_hand >= 1 and done_at_kill < total
    for k in ('stable', 'settling_time', 'overshoot', 'sse', 'feasible'):
        assert same(serial[k], dist[k]), k
    # The engine replaced the killed worker (the nanny restarts it under a new address).
    dask2.client.wait_for_workers(2, timeout=60)
    assert lost not in dask2.client.scheduler_info(n_workers=-1)['workers']


def run_cli(*args, timeout=90, env_extra=None):
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', **(env_extra or {}))
    t0 = time.monotonic()
    r = subprocess.run(FLEXCART + list(args), capture_output=True, text=True, timeout=timeout, env=env,
                       cwd=str(ROOT))
    return r, time.monotonic() - t0


@pytest.mark.parametrize('address', ['tcp://127.0.0.1:9', 'no-such-host.invalid:8786'])
def test_a_bad_scheduler_address_is_a_one_line_error(tmp_path, address):
    r, _ = run_cli('scan', '--plant', 'seed', '--scheduler', address, '--out', str(tmp_path), '--json',
                      env_extra={'FLEXCART_SCHEDULER_TIMEOUT': '3'})
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and 'scheduler' in lines[0] and address in lines[0], r.stderr
    assert 'Traceback' not in r.stderr and r.stdout == ''


def test_workers_and_scheduler_exclude_each_other(tmp_path):
    r, _ = run_cli('robust', '--kp', '40', '--kd', '1.8', '--workers', '2', '--scheduler', 'tcp://127.0.0.1:9')
    assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1


def test_cli_scan_on_workers_matches_serial_and_json_is_quiet(tmp_path):
    grid = ['--kp', '-50', '150', '201', '--kd', '-8', '10', '121']
    env = {'FLEXCART_PROGRESS_DELAY': '0'}
    r1, _ = run_cli('scan', '--plant', 'seed', *grid, '--out', str(tmp_path / 's'), '--no-figures', env_extra=env)
    r2, _ = run_cli('scan', '--plant', 'seed', *grid, '--out', str(tmp_path / 'd'), '--no-figures', '--workers', '2',
                    '--json', env_extra=env)
    assert r1.returncode == 0 and r2.returncode == 0, r1.stderr + r2.stderr
    n = cluster.scan_stride(201 * 121, cluster.TASK_ROWS)
    assert n > 1 and f'{n}/{n} tasks' in r1.stderr  # the bar, on stderr
    assert 'tasks' not in r2.stderr and r2.stderr.strip() == ''   # quiet under --json
    summary = json.loads(r2.stdout)
    assert summary['backend'] == 'dask' and summary['workers'] == 2
    a, b = np.load(tmp_path / 's' / 'scan.npz'), np.load(tmp_path / 'd' / 'scan.npz')
    for k in a.files:
        assert same(a[k], b[k]), k


def test_progress_reports_done_total_rate_and_time_left():
    out = io.StringIO()
    p = Progress(20, 'mc', stream=out, delay=0.0)
    for _ in range(20):
        p.update()
    lines = out.getvalue().strip().splitlines()
    assert lines[-1].startswith('mc [') and '20/20 tasks' in lines[-1] and 'tasks/s' in lines[-1]
    assert 'left' in lines[-1]
    assert 2 <= len(lines) <= 11                    # not a tty: a line per tenth, not per task
    quiet = io.StringIO()
    q = Progress(5, 'mc', enabled=False, stream=quiet, delay=0.0)
    q.update(5)
    assert quiet.getvalue() == ''


def test_a_scheduler_lost_mid_run_is_a_one_line_error_not_an_internal_one():
    """A killed scheduler ended `robust --scheduler` in "internal error: ClosedClientError" (or
    FutureCancelledError ... scheduler-connection-lost, an asyncio.CancelledError, not an
    Exception) after distributed.client's own ERROR traceback. A task's own error still raises."""
    from distributed.client import ClosedClientError, FutureCancelledError
    from flexcart_core.errors import FlexcartError

    class LostClient:
        def __init__(self, exc):
            self.exc = exc

        def map(self, *args, **kwargs):
            raise self.exc

    for exc in (ClosedClientError("Client is closed. Can't send update-graph message."),
                FutureCancelledError('robust_block-1', reason='scheduler-connection-lost')):
        with pytest.raises(FlexcartError, match=r'^the Dask cluster was lost mid-run \('):
            DaskBackend(LostClient(exc)).map(abs, [(1,), (2,)])
    with pytest.raises(ZeroDivisionError):
        DaskBackend(LostClient(ZeroDivisionError('a task'))).map(abs, [(1,)])


def test_ctrl_c_of_a_local_cluster_run_is_one_line_and_leaves_no_process():
    """The terminal sends Ctrl-C to the whole process group: every worker printed a
    KeyboardInterrupt traceback (69 lines) before `flexcart: interrupted`. The workers now start
    with SIGINT ignored; the flexcart process alone takes it and closes the cluster."""
    psutil = pytest.importorskip('psutil')
    err_path = Path(os.environ.get('TMPDIR', '/tmp')) / f'flexcart-ctrlc-{os.getpid()}.err'
    with open(err_path, 'w') as err:
        proc = subprocess.Popen([str(Path(__file__).resolve().parents[1] / 'tools' / 'flexcart'), 'robust', '--kp', '40',
                                 '--kd', '1.8', '--samples', '100000', '--workers', '2'],
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True,
                                env=dict(os.environ, FLEXCART_PROGRESS_DELAY='0'),
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while 'tasks' not in err_path.read_text() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)                           # the cluster is up and working
        assert proc.poll() is None, err_path.read_text()
        family = [psutil.Process(proc.pid)] + psutil.Process(proc.pid).children(recursive=True)
        assert len(family) >= 3                       # flexcart and its two workers at least
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=60) == 130
        text = err_path.read_text()
        assert 'Traceback' not in text and 'KeyboardInterrupt' not in text, text[-3000:]
        assert text.rstrip().splitlines()[-1] == 'flexcart: interrupted'
        _, alive = psutil.wait_procs(family[1:], timeout=10)
        assert not alive, alive
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        err_path.unlink(missing_ok=True)
