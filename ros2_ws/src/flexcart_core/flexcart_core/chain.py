"""Q5, longer chains: actuate the first cart, control the last, for N = 2, 3, 4 ... carts.

`chain_study` puts numbers on what stays and what changes with N:
    open loop   G1 = X_{N-1}/Va: order 2N+1, numerator degree N-1 (the force reaches the last cart
                through the N-1 spring-damper couplings, num = F prod_j (Bf_j s + Kf_j)), relative
                degree N+2; poles (rigid-body 0, armature, one real back-EMF mode, N-1 spring
                modes), zeros (-Kf_j/Bf_j, exact from the couplings), the dominant pole;
                DC behaviour (type 1: one pole at s = 0, so e_ss = 0 by the final value theorem
                wherever the loop is stable; G2(0) the terminal speed per volt); phase lag (the
                phase crossover w180 and the P-only gain limit 1/|G1(j w180)|).
    closed loop the batched gain-plane scan (flexcart_core.scan) of the PD on the last cart's
                position: stable and feasible counts, their Kp/Kd ranges, the best pair, and how
                close the plane comes to the spec when nothing meets it.
Chains longer than the parameters file repeat its last cart and coupling (params.with_n_carts).
Units: SI; Kp in V/m, Kd in V*s/m, times in s, overshoot in percent, frequencies in rad/s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from . import model
from .params import RigParams, with_n_carts

from .closedloop import closed_loop
from .pd import DEFAULT_TAU
from .scan.grid import DEFAULT_KD, DEFAULT_KP, grid
from .scan.result import ScanResult, scan_gain_plane
from .spec import SPEC_OVERSHOOT, SPEC_SETTLING_TIME

DEFAULT_CARTS = (2, 3, 4)


def open_loop_phase(num, den, w, zeros=None, poles=None) -> np.ndarray:
    """Continuous phase (rad) of num/den at s = j w (w > 0, rad/s), summed over the factors so it
    needs no unwrapping: sum arg(jw - z) - sum arg(jw - p) + arg(leading coefficient ratio).
    zeros/poles: the roots, when already known."""
    w = np.asarray(w, dtype=float)
    if zeros is None:
        zeros = model.roots_of(num) if len(num) > 1 else np.array([], dtype=complex)
    if poles is None:
        poles = model.roots_of(den)
    s = 1j * w[..., None]
    phase = np.sum(np.angle(s - zeros), axis=-1) - np.sum(np.angle(s - poles), axis=-1)
    # A negative gain would add pi; G1's leading coefficients are positive.
    return phase + (0.0 if num[0] * den[0] > 0 else math.pi)


def phase_crossover(num, den, w_min: float = 1e-3, w_max: float = 1e6) -> tuple[float, float]:
    """(w180, |G(j w180)|): the lowest frequency (rad/s) where the phase reaches -180 degrees, and
    the gain there; (nan, nan) if it never does in [w_min, w_max]."""
    zeros = model.roots_of(num) if len(num) > 1 else np.array([], dtype=complex)
    poles = model.roots_of(den)
    w = np.logspace(math.log10(w_min), math.log10(w_max), 4000)
    f = open_loop_phase(num, den, w, zeros, poles) + math.pi
    below = np.flatnonzero(f <= 0.0)
    if not below.size or below[0] == 0:
        return math.nan, math.nan
    k = below[0]
    w180 = brentq(lambda x: float(open_loop_phase(num, den, np.array([x]), zeros, poles)[0] + math.pi), w[k - 1], w[k],
                  xtol=1e-12, rtol=1e-13)
    return w180, float(abs(np.polyval(num, 1j * w180) / np.polyval(den, 1j * w180)))


def _ranges(mask: np.ndarray, r: ScanResult):
    if not mask.any():
        return None, None
    i, j = np.nonzero(mask)
    return ({'min': float(r.kp_values[i].min()), 'max': float(r.kp_values[i].max())},
            {'min': float(r.kd_values[j].min()), 'max': float(r.kd_values[j].max())})


def _argbest(values: np.ndarray, r: ScanResult):
    """(value, kp, kd) at the smallest finite entry, or None."""
    if not np.isfinite(values).any():
        return None
    i, j = np.unravel_index(int(np.nanargmin(np.where(np.isfinite(values), values, np.nan))), values.shape)
    return {'value': float(values[i, j]), 'kp': float(r.kp_values[i]), 'kd': float(r.kd_values[j]),
            'settling_time': float(r.settling_time[i, j]), 'overshoot': float(r.overshoot[i, j])}


def closest_approach(r: ScanResult) -> dict:
    """How near the stable points come to the spec (Ts < 5 s, OS < 10 %; e_ss = 0 at every stable
    point of a type-1 loop, so these two decide):
        min_settling_time  the shortest settling time among stable points with OS < 10 % (s)
        min_overshoot      the smallest overshoot among stable points with Ts < 5 s (%)
        min_spec_ratio     min over stable points of max(Ts/5 s, OS/10 %): < 1 means feasible;
                           above 1 it is the factor by which the best pair misses its worst
                           requirement, below 1 the margin of the best pair.
    Each entry: {'value', 'kp', 'kd', 'settling_time', 'overshoot'} or None (no such point)."""
    stable = r.stable & np.isfinite(r.settling_time) & np.isfinite(r.overshoot)
    ts = np.where(stable & (r.overshoot < SPEC_OVERSHOOT), r.settling_time, np.inf)
    os_ = np.where(stable & (r.settling_time < SPEC_SETTLING_TIME), r.overshoot, np.inf)
    ratio = np.where(stable, np.maximum(r.settling_time / SPEC_SETTLING_TIME, r.overshoot / SPEC_OVERSHOOT), np.inf)
    out = {'min_settling_time': _argbest(ts, r), 'min_overshoot': _argbest(os_, r),
           'min_spec_ratio': _argbest(ratio, r)}
    m = out['min_settling_time']
    out['settling_time_miss'] = None if m is None else max(0.0, m['value'] - SPEC_SETTLING_TIME)
    m = out['min_overshoot']
    out['overshoot_miss'] = None if m is None else max(0.0, m['value'] - SPEC_OVERSHOOT)
    return out


@dataclass
class ChainCase:
    """One chain length. Poles/zeros complex (1/s); gains V/m, V*s/m."""
    n_carts: int
    params: RigParams
    num: np.ndarray                  # G1 numerator (m/V), monic denominator, highest power first
    den: np.ndarray
    poles: np.ndarray                # roots of den, slowest first (exact 0 first)
    zeros: np.ndarray                # -Kf_j/Bf_j of each coupling (exact), ascending
    dominant_pole: dict              # model.dominant_pole of the non-zero poles
    armature_pole: complex           # the fastest pole (~ -Ra/La)
    back_emf_pole: complex | None    # the real mechanical pole (motor back-EMF damping the chain)
    spring_modes: list               # [{'pole', 'frequency', 'damping_ratio'}] upper half plane, by |p|
    integrators: int                 # poles exactly at s = 0 (the system type)
    g2_dc_gain: float                # terminal speed of the last cart per volt ((m/s)/V)
    w180: float                      # phase crossover (rad/s)
    p_gain_limit: float              # 1/|G1(j w180)|: P-only (Kd = 0) loop stable for 0 < Kp < this
    scan: ScanResult
    stable_ranges: tuple
    feasible_ranges: tuple
    approach: dict = field(default_factory=dict)
    sse_max_abs: float = math.nan    # max |e_ss| (final value theorem) over the stable points

    @property
    def order(self) -> int:
        return len(self.den) - 1

    @property
    def numerator_degree(self) -> int:
        return len(self.num) - 1

    @property
    def relative_degree(self) -> int:
        return self.order - self.numerator_degree

    @property
    def stable_count(self) -> int:
        return self.scan.stable_count

    @property
    def feasible_count(self) -> int:
        return self.scan.feasible_count

    @property
    def best(self):
        """(kp, kd, settling_time, overshoot) of the feasible pair settling fastest, or None."""
        return self.scan.best_feasible()

    def summary(self) -> dict:
        def c(z):
            return [float(np.real(z)), float(np.imag(z))]
        best = self.best
        return {
            'n_carts': self.n_carts, 'order': self.order, 'numerator_degree': self.numerator_degree,
            'relative_degree': self.relative_degree, 'type': self.integrators,
            'poles': [c(p) for p in self.poles], 'zeros': [c(z) for z in self.zeros],
            'dominant_pole': c(self.dominant_pole['pole']), 'armature_pole': c(self.armature_pole),
            'back_emf_pole': None if self.back_emf_pole is None else c(self.back_emf_pole),
            'spring_modes': [{'pole': c(m['pole']), 'frequency': m['frequency'], 'damping_ratio': m['damping_ratio']}
                             for m in self.spring_modes],
            'g2_dc_gain': self.g2_dc_gain, 'w180': self.w180, 'p_gain_limit': self.p_gain_limit,
            'stable_count': self.stable_count, 'stable_kp_range': self.stable_ranges[0],
            'stable_kd_range': self.stable_ranges[1], 'feasible_count': self.feasible_count,
            'feasible_kp_range': self.feasible_ranges[0], 'feasible_kd_range': self.feasible_ranges[1],
            'best_feasible': None if best is None else dict(zip(('kp', 'kd', 'settling_time', 'overshoot'), best)),
            'closest_approach': self.approach, 'sse_max_abs': self.sse_max_abs,
        }


@dataclass
class ChainStudy:
    cases: list                      # ChainCase per N, in the order asked
    tau: float
    form: str
    nested_stable: list              # [(N_a, N_b, stable(N_b) subset of stable(N_a) on the grid)]
    common_feasible_count: int       # grid pairs feasible for every N
    reference_gains: tuple | None    # the first N's best pair
    reference_results: list          # [{'n_carts', 'stable', 'settling_time', 'overshoot', 'feasible'}]

    def case(self, n_carts: int) -> ChainCase:
        return next(c for c in self.cases if c.n_carts == n_carts)

    def summary(self) -> dict:
        return {'tau': self.tau, 'pd_form': self.form, 'cases': [c.summary() for c in self.cases],
                'nested_stable': [list(x) for x in self.nested_stable],
                'common_feasible_count': self.common_feasible_count,
                'reference_gains': self.reference_gains, 'reference_results': self.reference_results}


def chain_case(params: RigParams, n_carts: int, kp_values, kd_values, tau: float = DEFAULT_TAU,
               form: str = 'filtered-derivative') -> ChainCase:
    """Open-loop facts and the gain-plane scan for a chain of n_carts built from params."""
    p = with_n_carts(params, n_carts)
    num, den = model.g1_coefficients(p)
    poles = model.roots_of(den)
    zeros = np.sort(np.array([-k / b for k, b in zip(p.spring_stiffness, p.spring_damping) if b > 0],
                             dtype=complex).real).astype(complex)
    nonzero = [complex(z) for z in poles if complex(z) != 0]
    armature = min(nonzero, key=lambda z: z.real)
    real_mech = [z for z in nonzero if z.imag == 0 and z != armature]
    springs = sorted(({'pole': z, 'frequency': abs(z), 'damping_ratio': -z.real / abs(z)}
                      for z in nonzero if z.imag > 0), key=lambda m: m['frequency'])
    w180, gain180 = phase_crossover(num, den)
    r = scan_gain_plane(num, den, kp_values, kd_values, tau=tau, form=form)
    sse = np.where(r.stable, r.sse, np.nan)
    return ChainCase(
        n_carts=n_carts, params=p, num=num, den=den, poles=poles, zeros=zeros,
        dominant_pole=model.dominant_pole(poles), armature_pole=armature,
        back_emf_pole=max(real_mech, key=lambda z: z.real) if real_mech else None,
        spring_modes=springs, integrators=int(sum(complex(z) == 0 for z in poles)),
        g2_dc_gain=float(num[-1] / den[-2]), w180=w180,
        p_gain_limit=1.0 / gain180 if gain180 == gain180 else math.nan,
        scan=r, stable_ranges=_ranges(r.stable, r), feasible_ranges=_ranges(r.feasible, r),
        approach=closest_approach(r),
        sse_max_abs=float(np.nanmax(np.abs(sse))) if r.stable.any() else math.nan)


def chain_study(params: RigParams, carts=DEFAULT_CARTS, kp_values=None, kd_values=None,
                tau: float = DEFAULT_TAU, form: str = 'filtered-derivative') -> ChainStudy:
    """ChainCase for every N in carts (sorted, duplicates dropped) on one (Kp, Kd) grid (default: DEFAULT_KP x DEFAULT_KD),
    plus the comparisons across N: whether each stable region lies inside the previous one, how
    many pairs are feasible for every N, and what the first N's best pair does on the others."""
    carts = tuple(sorted({int(n) for n in carts}))   # shortest first: "longer" reads left to right
    if not carts:
        raise ValueError('carts: at least one chain length')
    kp_values = grid(DEFAULT_KP) if kp_values is None else np.asarray(kp_values, dtype=float)
    kd_values = grid(DEFAULT_KD) if kd_values is None else np.asarray(kd_values, dtype=float)
    cases = [chain_case(params, n, kp_values, kd_values, tau, form) for n in carts]
    nested = [(a.n_carts, b.n_carts, bool(np.all(b.scan.stable <= a.scan.stable)))
              for a, b in zip(cases, cases[1:])]
    common = np.logical_and.reduce([c.scan.feasible for c in cases])
    reference = cases[0].best
    results = []
    if reference is not None:
        kp, kd = reference[0], reference[1]
        for c in cases:
            cl = closed_loop(c.num, c.den, kp, kd, tau=tau, form=form)
            results.append({'n_carts': c.n_carts, 'stable': cl.stable,
                            'settling_time': cl.stepinfo['SettlingTime'], 'overshoot': cl.stepinfo['Overshoot'],
                            'sse': cl.sse, 'feasible': cl.feasible})
    return ChainStudy(cases=cases, tau=float(tau), form=form, nested_stable=nested,
                      common_feasible_count=int(common.sum()),
                      reference_gains=None if reference is None else (reference[0], reference[1]),
                      reference_results=results)
