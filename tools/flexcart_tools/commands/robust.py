"""`flexcart robust --kp KP --kd KD`: Monte Carlo of the PD loop over the rig's parameter uncertainty."""
from __future__ import annotations

from . import common


def register(sub) -> None:
    p = sub.add_parser('robust', help='Monte Carlo over parameter uncertainty: share of samples stable / meeting the spec',
                       description='Sample the uncertain rig parameters (uniform, relative half-widths), rebuild G1 '
                                   'from the physics for each sample and report the fraction of samples that are '
                                   'stable and meet each requirement, and the worst case.')
    common.add_controller_args(p)
    common.add_monte_carlo_args(p, samples=1000)
    common.add_plant_args(p)
    common.add_backend_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    common.check_controller_args(args, tau_zero=True)
    plant, uncertainty = common.monte_carlo_setup(args)
    from flexcart_core.cluster import TASK_ROWS, tile
    from flexcart_core.robust import robust_check
    with common.backend_from_args(args) as backend:
        rep = robust_check(plant.params, args.kp, args.kd, samples=args.samples, seed=args.seed,
                           uncertainty=uncertainty, tau=args.tau, form=args.pd_form, backend=backend,
                           progress=common.progress_from_args(args, len(tile(args.samples, 1, TASK_ROWS)), 'monte carlo'))
    if args.json:
        common.print_json(rep)
        return 0
    unc = ', '.join(f'{k} +-{100 * v:g} %' for k, v in rep['uncertainty'].items())
    print(f'Monte Carlo: {rep["samples"]} samples (seed {rep["seed"]}), uniform: {unc}')
    print(f'PD {rep["pd_form"]}: Kp = {rep["kp"]:g} V/m, Kd = {rep["kd"]:g} V*s/m, tau = {rep["tau"]:g} s')
    f = rep['fractions']
    print(f'stable:               {100 * f["stable"]:6.2f} %')
    print(f'settling time < 5 s:  {100 * f["settling"]:6.2f} %')
    print(f'overshoot < 10 %:     {100 * f["overshoot"]:6.2f} %')
    print(f'|sse| < 5 %:          {100 * f["sse"]:6.2f} %')
    print(f'all requirements:     {100 * f["all"]:6.2f} %')
    w = rep['worst_case']
    if 'settling_time' in w:
        print(f'worst case (stable samples): settling time {w["settling_time"]:.4f} s, overshoot {w["overshoot"]:.3f} %, '
              f'|sse| {w["abs_sse"]:.3g}')
    if w['unstable_samples']:
        print(f'unstable samples: {w["unstable_samples"]}')
    return 0
