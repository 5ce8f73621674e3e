"""The gain-plane scan: the (Kp, Kd) grid split into tasks (cluster.scan_tasks), each task one
batched pass of the polynomial and metric stages, and the maps assembled in a ScanResult."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..pd import DEFAULT_TAU
from ..spec import requirements
from .metrics import loop_metrics
from .polynomials import pd_loop_polynomials

# 'march' is the shared time march that brackets both the band exit and the peaks.
STAGES = ('polynomials', 'roots', 'stability', 'residues', 'march', 'settling', 'overshoot', 'fallback')


@dataclass
class ScanResult:
    """Maps over the grid, indexed [i_kp, j_kd]. Times in s, overshoot in percent; NaN where
    unstable. poles: (Nkp, Nkd, n) closed-loop poles, NaN where the Routh table already shows
    the loop unstable (no eigenvalues computed there)."""
    kp_values: np.ndarray
    kd_values: np.ndarray
    tau: float
    form: str
    stable: np.ndarray
    settling_time: np.ndarray
    overshoot: np.ndarray
    damping_ratio: np.ndarray
    sse: np.ndarray
    feasible: np.ndarray
    poles: np.ndarray
    fallback_count: int = 0
    eig_rows: int = 0
    timings: dict = field(default_factory=dict)

    @property
    def stable_count(self) -> int:
        return int(self.stable.sum())

    @property
    def feasible_count(self) -> int:
        return int(self.feasible.sum())

    def best_feasible(self):
        """(kp, kd, settling_time, overshoot) of the feasible point with the shortest settling time."""
        if not self.feasible.any():
            return None
        ts = np.where(self.feasible, self.settling_time, np.inf)
        i, j = np.unravel_index(int(np.argmin(ts)), ts.shape)
        return (float(self.kp_values[i]), float(self.kd_values[j]), float(self.settling_time[i, j]),
                float(self.overshoot[i, j]))

    def feasible_ranges(self):
        """({'min','max'} of Kp, of Kd) over the feasible points, or None."""
        if not self.feasible.any():
            return None, None
        i, j = np.nonzero(self.feasible)
        return ({'min': float(self.kp_values[i].min()), 'max': float(self.kp_values[i].max())},
                {'min': float(self.kd_values[j].min()), 'max': float(self.kd_values[j].max())})

    def summary(self) -> dict:
        kp_range, kd_range = self.feasible_ranges()
        best = self.best_feasible()
        return {
            'grid': {'kp': {'min': float(self.kp_values[0]), 'max': float(self.kp_values[-1]), 'n': int(self.kp_values.size)},
                     'kd': {'min': float(self.kd_values[0]), 'max': float(self.kd_values[-1]), 'n': int(self.kd_values.size)},
                     'points': int(self.stable.size)},
            'tau': self.tau, 'pd_form': self.form,
            'stable_count': self.stable_count,
            'feasible_count': self.feasible_count,
            'feasible_kp_range': kp_range,
            'feasible_kd_range': kd_range,
            'best_feasible': None if best is None else
            {'kp': best[0], 'kd': best[1], 'settling_time': best[2], 'overshoot': best[3]},
            'requirements': requirements(),
            'fallback_points': self.fallback_count,
            'timings_s': {k: float(v) for k, v in self.timings.items()},
        }

    def save_npz(self, path) -> None:
        np.savez_compressed(path, kp=self.kp_values, kd=self.kd_values, stable=self.stable,
                            settling_time=self.settling_time, overshoot=self.overshoot,
                            damping_ratio=self.damping_ratio, sse=self.sse, feasible=self.feasible,
                            poles=self.poles, tau=self.tau, pd_form=self.form)


def scan_block(plant_num, plant_den, kp, kd, tau: float, form: str, settling_band: float = 0.02) -> dict:
    """One task of a scan: loop_metrics for the grid points (kp[i], kd[i]) (flattened)."""
    timings: dict = {}
    t0 = time.perf_counter()
    open_num, char, sse = pd_loop_polynomials(plant_num, plant_den, kp, kd, tau, form)
    timings['polynomials'] = time.perf_counter() - t0
    out = loop_metrics(open_num, char, sse, settling_band=settling_band, timings=timings)
    out['timings'] = timings
    return out


def scan_gain_plane(plant_num, plant_den, kp_values, kd_values, tau: float = DEFAULT_TAU,
                    form: str = 'filtered-derivative', *, settling_band: float = 0.02,
                    backend=None, progress=None) -> ScanResult:
    """Scan the (Kp, Kd) grid for the PD loop around G1 = plant_num/plant_den (unity feedback).

    The grid points are split into tasks of cluster.TASK_ROWS points (the same split for every
    backend); backend: cluster.SerialBackend (default) or cluster.DaskBackend; progress: a
    cluster.Progress (or None). timings_s sums the tasks' stage times (on whatever ran them)."""
    from .. import cluster
    kp_values = np.asarray(kp_values, dtype=float).ravel()
    kd_values = np.asarray(kd_values, dtype=float).ravel()
    backend = backend if backend is not None else cluster.SerialBackend()
    t_all = time.perf_counter()
    pn = np.asarray(plant_num, dtype=float)
    pd = np.asarray(plant_den, dtype=float)
    points = kp_values.size * kd_values.size
    stride = cluster.scan_stride(points, cluster.TASK_ROWS)
    # Task b: the flat points b::stride of meshgrid(kp, kd, indexing='ij'), built on the worker.
    pack = not getattr(backend, 'in_process', False)
    tasks = [(pn, pd, kp_values, kd_values, b, stride, float(tau), form, settling_band, pack)
             for b in range(stride)]
    maps = cluster.ScanMaps(points, stride)       # filled as the tasks' results come in
    parts = backend.map(cluster.scan_task, tasks, progress=progress, on_result=maps.add)
    timings: dict = {}
    for part in parts:
        for k, v in part['timings'].items():
            timings[k] = timings.get(k, 0.0) + v
    out = maps.maps
    timings['total'] = time.perf_counter() - t_all
    shape = (kp_values.size, kd_values.size)
    return ScanResult(kp_values=kp_values, kd_values=kd_values, tau=float(tau), form=form,
                      stable=out['stable'].reshape(shape), settling_time=out['settling_time'].reshape(shape),
                      overshoot=out['overshoot'].reshape(shape), damping_ratio=out['damping_ratio'].reshape(shape),
                      sse=out['sse'].reshape(shape), feasible=out['feasible'].reshape(shape),
                      poles=out['roots'].reshape(shape + (-1,)),
                      fallback_count=int(sum(p['fallback_count'] for p in parts)),
                      eig_rows=int(sum(p['eig_rows'] for p in parts)), timings=timings)
