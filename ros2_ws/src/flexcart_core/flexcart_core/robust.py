"""Robust design: Monte Carlo over the rig's parameter uncertainty, on the batched scan core.

Each sample draws every uncertain parameter uniformly in nominal * (1 +- width) (independently
per cart / per spring for the per-cart lists), builds G1 from the physics
(flexcart_core.model.g1_coefficients) and the PD loop is evaluated for all samples (and all
gain pairs) in one batch by scan.loop_metrics: stability, exact settling time and overshoot, SSE.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .errors import FlexcartError
from .pd import DEFAULT_TAU
from .scan.metrics import loop_metrics
from .scan.polynomials import pd_loop_polynomials
from .scan.result import scan_gain_plane
from .spec import spec_masks

# Relative half-widths of the uniform uncertainty (issue 6 defaults).
DEFAULT_UNCERTAINTY = {
    'masses': 0.10,
    'spring_stiffness': 0.10,
    'spring_damping': 0.20,
    'armature_resistance': 0.10,
}
# Rows per task: cluster.TASK_ROWS (the same split serial and distributed).


def parse_uncertainty(items, params) -> dict:
    """['masses=0.1', 'armature_resistance=0'] -> {key: width}, starting from the defaults.

    Keys are RigParams fields holding positive numbers (or lists of them); widths in [0, 1)."""
    spec = dict(DEFAULT_UNCERTAINTY)
    numeric = {k for k, v in params.as_dict().items()
               if isinstance(v, float) or (isinstance(v, list) and v and all(isinstance(x, float) for x in v))}
    for item in items or []:
        key, sep, value = item.partition('=')
        key = key.strip()
        if not sep:
            raise FlexcartError(f'--uncertainty expects KEY=FRACTION, got {item!r}')
        if key not in numeric:
            raise FlexcartError(f'--uncertainty: unknown or non-numeric parameter {key!r} '
                                f'(choose from {", ".join(sorted(numeric))})')
        try:
            width = float(value)
        except ValueError:
            raise FlexcartError(f'--uncertainty {key}: {value!r} is not a number') from None
        if not (math.isfinite(width) and 0.0 <= width < 1.0):
            raise FlexcartError(f'--uncertainty {key}: the relative width must be in [0, 1), got {value}')
        spec[key] = width
    return spec


@dataclass
class PlantSamples:
    num: np.ndarray              # (S, nb) G1 numerators, highest power first
    den: np.ndarray              # (S, nd) monic denominators
    values: list                 # per sample: {key: sampled value(s)}
    uncertainty: dict
    seed: int | None

    @property
    def count(self) -> int:
        return self.num.shape[0]


def sample_plants(params, samples: int, uncertainty: dict | None = None, seed: int | None = None) -> PlantSamples:
    """Draw `samples` perturbed rigs and their G1 coefficients (the first is not special)."""
    from . import model
    uncertainty = DEFAULT_UNCERTAINTY if uncertainty is None else uncertainty
    rng = np.random.default_rng(seed)
    base = params.as_dict()
    nums, dens, values = [], [], []
    for _ in range(samples):
        changes = {}
        for key, width in uncertainty.items():
            nominal = base[key]
            if isinstance(nominal, list):
                factor = 1.0 + width * rng.uniform(-1.0, 1.0, len(nominal))
                changes[key] = [float(v * f) for v, f in zip(nominal, factor)]
            else:
                changes[key] = float(nominal * (1.0 + width * rng.uniform(-1.0, 1.0)))
        num, den = model.g1_coefficients(params.replace(**changes))
        nums.append(np.asarray(num, float))
        dens.append(np.asarray(den, float))
        values.append(changes)
    nb = max(n.size for n in nums)
    nd = max(d.size for d in dens)
    num_arr = np.array([np.concatenate([np.zeros(nb - n.size), n]) for n in nums])
    den_arr = np.array([np.concatenate([np.zeros(nd - d.size), d]) for d in dens])
    return PlantSamples(num_arr, den_arr, values, dict(uncertainty), seed)


METRIC_KEYS = ('stable', 'settling_time', 'overshoot', 'sse', 'feasible')
SPEC_KEYS = ('stable', 'settling', 'overshoot', 'sse', 'all')


def _block_metrics(num, den, kp, kd, tau, form, timings):
    """Metrics of every (sample, gain pair) of a block: (Sb, Pb) arrays (rows sample-major)."""
    Sb, Pb = num.shape[0], kp.size
    si = np.repeat(np.arange(Sb), Pb)
    gi = np.tile(np.arange(Pb), Sb)
    t0 = time.perf_counter()
    open_num, char, sse = pd_loop_polynomials(num[si], den[si], kp[gi], kd[gi], tau, form)
    timings['polynomials'] = timings.get('polynomials', 0.0) + time.perf_counter() - t0
    res = loop_metrics(open_num, char, sse, timings=timings)
    out = {k: res[k].reshape(Sb, Pb) for k in METRIC_KEYS}
    out['fallback_count'] = res['fallback_count']
    return out


def robust_block(num, den, kp, kd, tau: float, form: str, reduce: bool) -> dict:
    """One task of the Monte Carlo: samples (num, den) x gain pairs (kp, kd).

    reduce=False: the (Sb, Pb) metric arrays; reduce=True: per gain pair, the counts of samples
    stable / meeting each requirement / all (SPEC_KEYS), (Pb,) of the smallest unsigned integer
    type that holds Sb (uint8 up to 255 samples: 1 B per count to send back, not 8; exact)."""
    timings: dict = {}
    m = _block_metrics(num, den, kp, kd, tau, form, timings)
    if reduce:
        small = np.min_scalar_type(num.shape[0])
        out = {k: v.astype(small) for k, v in spec_counts(m).items()}
    else:
        out = {k: m[k] for k in METRIC_KEYS}
    out['fallback_count'] = m['fallback_count']
    out['timings'] = timings
    return out


def _run_blocks(plants: PlantSamples, kp, kd, tau, form, reduce, backend, progress, timings):
    from . import cluster
    backend = backend if backend is not None else cluster.SerialBackend()
    kp = np.atleast_1d(np.asarray(kp, float)).ravel()
    kd = np.atleast_1d(np.asarray(kd, float)).ravel()
    tiles = cluster.tile(plants.count, kp.size, cluster.TASK_ROWS)
    gain_blocks: dict = {}       # one array object per gain block, shared by every sample's task
    for _, g in tiles:
        if id(g) not in gain_blocks:
            gain_blocks[id(g)] = (kp[g], kd[g])
    tasks = [(plants.num[s0:s1], plants.den[s0:s1], *gain_blocks[id(g)], float(tau), form, reduce)
             for (s0, s1), g in tiles]
    parts = backend.map(robust_block, tasks, progress=progress)
    if timings is not None:
        for part in parts:
            for k, v in part['timings'].items():
                timings[k] = timings.get(k, 0.0) + v
    return kp, kd, tiles, parts


def evaluate_gains(plants: PlantSamples, kp, kd, tau: float = DEFAULT_TAU, form: str = 'filtered-derivative',
                   timings: dict | None = None, *, backend=None, progress=None) -> dict:
    """Metrics for every (sample, gain pair): arrays of shape (S, P) for P gain pairs.

    Split into (samples x gains) tasks of <= cluster.TASK_ROWS loops, run on `backend`."""
    kp, kd, tiles, parts = _run_blocks(plants, kp, kd, tau, form, False, backend, progress, timings)
    S, P = plants.count, kp.size
    result = {k: np.empty((S, P), dtype=bool if k in ('stable', 'feasible') else float) for k in METRIC_KEYS}
    for ((s0, s1), g), part in zip(tiles, parts):
        for k in METRIC_KEYS:
            result[k][s0:s1, g] = part[k]
    result['fallback_count'] = int(sum(p['fallback_count'] for p in parts))
    return result


def spec_counts(m: dict) -> dict:
    """Numbers of samples (axis 0) stable / meeting each requirement / all, per gain pair (int64)."""
    stable = m['stable']
    ok = spec_masks(stable, m['settling_time'], m['overshoot'], m['sse'])
    return {'stable': stable.sum(axis=0, dtype=np.int64), 'settling': ok['settling'].sum(axis=0, dtype=np.int64),
            'overshoot': ok['overshoot'].sum(axis=0, dtype=np.int64), 'sse': ok['sse'].sum(axis=0, dtype=np.int64),
            'all': m['feasible'].sum(axis=0, dtype=np.int64)}


def spec_fractions(m: dict) -> dict:
    """Shares of samples (axis 0) stable / meeting each requirement / all, per gain pair."""
    samples = m['stable'].shape[0]
    return {k: v / samples for k, v in spec_counts(m).items()}


def robust_shares(plants: PlantSamples, kp, kd, tau: float = DEFAULT_TAU, form: str = 'filtered-derivative',
                  timings: dict | None = None, *, backend=None, progress=None) -> dict:
    """spec_fractions of every gain pair without the (S, P) arrays: each task returns its
    samples' counts per gain pair; the counts are summed (exact integers, any order)."""
    kp, kd, tiles, parts = _run_blocks(plants, kp, kd, tau, form, True, backend, progress, timings)
    counts = {k: np.zeros(kp.size, np.int64) for k in SPEC_KEYS}
    for (_, g), part in zip(tiles, parts):
        for k in SPEC_KEYS:
            counts[k][g] += part[k]
    out = {k: v / plants.count for k, v in counts.items()}
    out['counts'] = counts
    out['fallback_count'] = int(sum(p['fallback_count'] for p in parts))
    return out


def robust_check(params, kp: float, kd: float, *, samples: int = 1000, seed: int | None = 0,
                 uncertainty: dict | None = None, tau: float = DEFAULT_TAU, form: str = 'filtered-derivative',
                 backend=None, progress=None) -> dict:
    """Monte Carlo report of one gain pair: fractions and the worst case."""
    plants = sample_plants(params, samples, uncertainty, seed)
    m = evaluate_gains(plants, [kp], [kd], tau, form, backend=backend, progress=progress)
    frac = {k: float(v[0]) for k, v in spec_fractions(m).items()}
    stable = m['stable'][:, 0]
    ts = m['settling_time'][:, 0]
    os_ = m['overshoot'][:, 0]
    sse = m['sse'][:, 0]
    worst = {'unstable_samples': int((~stable).sum())}
    if stable.any():
        k_ts = int(np.nanargmax(np.where(stable, ts, -np.inf)))
        k_os = int(np.nanargmax(np.where(stable, os_, -np.inf)))
        worst.update({
            'settling_time': float(ts[k_ts]), 'settling_time_sample': k_ts,
            'settling_time_params': plants.values[k_ts],
            'overshoot': float(os_[k_os]), 'overshoot_sample': k_os,
            'overshoot_params': plants.values[k_os],
            'abs_sse': float(np.nanmax(np.abs(sse[stable]))),
        })
    if (~stable).any():
        k_u = int(np.flatnonzero(~stable)[0])
        worst['unstable_example_params'] = plants.values[k_u]
    return {'kp': float(kp), 'kd': float(kd), 'tau': float(tau), 'pd_form': form,
            'samples': plants.count, 'seed': seed, 'uncertainty': plants.uncertainty,
            'fractions': frac,
            'fraction_stable': frac['stable'], 'fraction_settling': frac['settling'],
            'fraction_overshoot': frac['overshoot'], 'fraction_sse': frac['sse'], 'fraction_all': frac['all'],
            'worst_case': worst, 'fallback_points': m['fallback_count']}


@dataclass
class DesignResult:
    kp_values: np.ndarray
    kd_values: np.ndarray
    nominal_feasible: np.ndarray      # (Nkp, Nkd)
    nominal_settling: np.ndarray
    share: np.ndarray                 # share of samples meeting all requirements (NaN off the candidates)
    kp: float | None
    kd: float | None
    best_share: float
    nominal_settling_time: float
    nominal_overshoot: float
    samples: int
    seed: int | None
    uncertainty: dict
    timings: dict = field(default_factory=dict)

    def summary(self) -> dict:
        robust = np.nan_to_num(self.share, nan=0.0) >= 1.0
        return {'kp': self.kp, 'kd': self.kd, 'share_meeting_spec': self.best_share,
                'nominal_settling_time': self.nominal_settling_time, 'nominal_overshoot': self.nominal_overshoot,
                'samples': self.samples, 'seed': self.seed, 'uncertainty': self.uncertainty,
                'grid': {'kp': [float(self.kp_values[0]), float(self.kp_values[-1]), int(self.kp_values.size)],
                         'kd': [float(self.kd_values[0]), float(self.kd_values[-1]), int(self.kd_values.size)]},
                'nominal_feasible_count': int(self.nominal_feasible.sum()),
                'robust_feasible_count': int(robust.sum()),
                'timings_s': {k: float(v) for k, v in self.timings.items()}}


def design_gains(plant_num, plant_den, params, kp_values, kd_values, *, samples: int = 200, seed: int | None = 0,
                 uncertainty: dict | None = None, tau: float = DEFAULT_TAU,
                 form: str = 'filtered-derivative', backend=None, progress_factory=None) -> DesignResult:
    """Gains on the nominal-feasible grid points maximising the share of samples meeting the spec;
    ties broken by the shortest nominal settling time."""
    timings: dict = {}
    t0 = time.perf_counter()
    mk = progress_factory or (lambda total, label: None)
    from . import cluster
    n_grid = np.size(kp_values) * np.size(kd_values)
    nominal = scan_gain_plane(plant_num, plant_den, kp_values, kd_values, tau, form, backend=backend,
                              progress=mk(len(cluster.scan_tasks(n_grid, cluster.TASK_ROWS)), 'nominal scan'))
    timings['nominal_scan'] = time.perf_counter() - t0
    share = np.full(nominal.stable.shape, np.nan)
    cand = np.argwhere(nominal.feasible)
    t0 = time.perf_counter()
    plants = sample_plants(params, samples, uncertainty, seed)
    timings['sampling'] = time.perf_counter() - t0
    kp = kd = None
    best = 0.0
    ts_best = os_best = math.nan
    if cand.size:
        t0 = time.perf_counter()
        frac = robust_shares(plants, nominal.kp_values[cand[:, 0]], nominal.kd_values[cand[:, 1]], tau, form,
                             backend=backend, progress=mk(len(cluster.tile(plants.count, len(cand), cluster.TASK_ROWS)),
                                                          'monte carlo'))['all']
        timings['monte_carlo'] = time.perf_counter() - t0
        share[cand[:, 0], cand[:, 1]] = frac
        ts_nom = nominal.settling_time[cand[:, 0], cand[:, 1]]
        order = np.lexsort((ts_nom, -frac))      # max share first, then shortest nominal Ts
        k = int(order[0])
        i, j = cand[k]
        kp, kd = float(nominal.kp_values[i]), float(nominal.kd_values[j])
        best = float(frac[k])
        ts_best, os_best = float(nominal.settling_time[i, j]), float(nominal.overshoot[i, j])
    return DesignResult(nominal.kp_values, nominal.kd_values, nominal.feasible, nominal.settling_time, share,
                        kp, kd, best, ts_best, os_best, plants.count, seed, plants.uncertainty, timings)

