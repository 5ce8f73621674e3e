"""What every section of the report works from, and the results sections share (computed once).

Units: SI; gains Kp (V/m), Kd (V*s/m), tau (s). The gain plane of Part 2 and of Q5 is the
assignment's grid, the one `flexcart scan` uses by default (`flexcart_core.scan.grid.DEFAULT_KP/KD`:
Kp -200..200 step 1, Kd -10..10 step 0.1), so every count, range and best pair of the page is the one
`flexcart scan --json` prints for the same plant: both come from `ScanResult.summary()`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from flexcart_core.scan.grid import DEFAULT_KD as ASSIGNMENT_KD
from flexcart_core.scan.grid import DEFAULT_KP as ASSIGNMENT_KP
from flexcart_core.scan.grid import grid

PLANTS = ('derived', 'seed')


class SectionSkipped(Exception):
    """A section cannot be produced for these inputs (the page says why, without numbers)."""


@dataclass
class Section:
    key: str
    title: str
    data: Callable[['ReportContext'], dict]     # ReportContext -> the section's numbers and figures


@dataclass
class ReportContext:
    """Inputs of the page. `plant` picks G1 for the transfer-function sections ('derived': from
    the parameters; 'seed': the seed's printed G1); the time simulations always integrate the
    physical model of the parameters. cache['ladder_graph'] ('none', 'lockstep', 'all') and
    cache['ladder_steps'] choose what the ladder section runs."""
    params: object                      # RigParams
    kp: float | None = None             # chosen PD gains (None: the scan's best feasible pair)
    kd: float | None = None
    tau: float = 0.005
    form: str = 'filtered-derivative'
    step_size: float = 0.1              # m, reference step of the closed-loop simulation
    plant: str = 'derived'
    scan_kp: tuple = ASSIGNMENT_KP      # (min, max, points) of the gain-plane scan, V/m
    scan_kd: tuple = ASSIGNMENT_KD      # (min, max, points), V*s/m
    chain_carts: tuple = (2, 3, 4)      # chain lengths compared in Q5
    chain_kp: tuple = ASSIGNMENT_KP
    chain_kd: tuple = ASSIGNMENT_KD
    cache: dict = field(default_factory=dict)

    def _once(self, key, compute):
        if key not in self.cache:
            self.cache[key] = compute()
        return self.cache[key]

    @property
    def g1(self) -> tuple[np.ndarray, np.ndarray]:
        """(num, den) of the plant's G1 (monic den, trailing 0)."""
        from flexcart_core import model
        if self.plant == 'seed':
            return np.array(model.SEED_G1_NUM, float), np.array(model.SEED_G1_DEN, float)
        return self.physical_g1

    @property
    def physical_g1(self) -> tuple[np.ndarray, np.ndarray]:
        """G1 derived from the parameters (what the time simulations integrate)."""
        from flexcart_core import model
        return self._once('g1', lambda: model.g1_coefficients(self.params))

    @property
    def g2(self) -> tuple[np.ndarray, np.ndarray]:
        num, den = self.g1
        return num, den[:-1]

    @property
    def facts(self) -> dict:
        """modelfacts.model_facts of the plant's G1 (what `flexcart model --json` prints)."""
        from flexcart_core.modelfacts import model_facts
        return self._once(('facts', self.plant), lambda: model_facts(*self.g1, self.params, self.plant))

    def scan(self):
        """The gain-plane ScanResult of the plant's G1 on scan_kp x scan_kd."""
        from flexcart_core.scan import scan_gain_plane
        return self._once(('scan', self.plant), lambda: scan_gain_plane(
            *self.g1, grid(self.scan_kp), grid(self.scan_kd), tau=self.tau, form=self.form))

    def scan_summary(self) -> dict:
        """ScanResult.summary(): the dict `flexcart scan --json` prints (without its file names)."""
        return self._once(('scan-summary', self.plant), lambda: self.scan().summary())

    def chosen_gains(self) -> tuple[float, float, str]:
        """(Kp, Kd, how they were chosen): the user's, else the scan's best feasible pair."""
        if self.kp is not None and self.kd is not None:
            return self.kp, self.kd, 'given on the command line'
        best = self.scan_summary()['best_feasible']
        if best is None:
            raise SectionSkipped('no gains: the scan found no feasible pair; pass --kp and --kd')
        return best['kp'], best['kd'], 'the feasible pair of the scan with the shortest settling time'

    def closed_loop(self, kp: float, kd: float):
        from flexcart_core.closedloop import closed_loop
        return self._once(('cl', self.plant, kp, kd), lambda: closed_loop(*self.g1, kp, kd, tau=self.tau,
                                                                          form=self.form))

    def simulations(self, kp: float, kd: float, duration: float = 10.0) -> dict:
        """{'linear': SimResult, 'rig': SimResult} of a step_size step with these gains."""
        from flexcart_core.simulate import simulate
        return self._once(('sim', kp, kd, duration), lambda: {
            fid: simulate(self.params, kp, kd, setpoint=self.step_size, duration=duration, fidelity=fid,
                          tau=self.tau, pd_form=self.form) for fid in ('linear', 'rig')})

    def chain_study(self):
        """The N-cart study (flexcart_core.chain) over chain_carts on chain_kp x chain_kd."""
        from flexcart_core.params import ParamsError
        from flexcart_core import chain

        def compute():
            try:
                return chain.chain_study(self.params, self.chain_carts, grid(self.chain_kp),
                                         grid(self.chain_kd), tau=self.tau, form=self.form)
            except ParamsError as exc:
                raise SectionSkipped(f'the chains cannot be built from these parameters ({exc})') from None
        return self._once('chain', compute)
