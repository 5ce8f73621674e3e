"""`flexcart design`: gains maximising the share of Monte Carlo samples that meet the spec."""
from __future__ import annotations

from . import common
from flexcart_core.scan.grid import DESIGN_KD, DESIGN_KP


def register(sub) -> None:
    p = sub.add_parser('design', help='robust gain choice: maximise the share of parameter samples meeting the spec',
                       description='Scan the gain grid nominally, then evaluate every nominal-feasible gain pair on '
                                   'Monte Carlo samples of the rig; pick the pair with the largest share of samples '
                                   'meeting Ts < 5 s, OS < 10 %, |SSE| < 5 % (ties: shortest nominal settling time). '
                                   'Writes design.json and robust_region.png to --out.')
    common.add_grid_args(p, kp=DESIGN_KP, kd=DESIGN_KD)
    p.add_argument('--out', metavar='DIR', default='flexcart-design', help='output folder (default ./flexcart-design)')
    common.add_monte_carlo_args(p, samples=200)
    common.add_controller_args(p, gains=None)
    common.add_plant_args(p)
    common.add_backend_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    common.check_controller_args(args, gains=False, tau_zero=True)
    kp = common.grid_from_args(args.kp, DESIGN_KP, '--kp')
    kd = common.grid_from_args(args.kd, DESIGN_KD, '--kd')
    common.check_grid_size(kp.size, kd.size)
    plant, uncertainty = common.monte_carlo_setup(args)
    out = common.make_out_dir(args.out)
    from flexcart_core.robust import design_gains
    from ..plots.design import design_figure
    with common.backend_from_args(args) as backend:
        result = design_gains(plant.num, plant.den, plant.params, kp, kd, samples=args.samples, seed=args.seed,
                              uncertainty=uncertainty, tau=args.tau, form=args.pd_form, backend=backend,
                              progress_factory=lambda total, label: common.progress_from_args(args, total, label))
    summary = result.summary()
    summary['tau'] = args.tau
    summary['pd_form'] = args.pd_form
    summary['figure'] = design_figure(result, out / 'robust_region.png')
    common.write_json(out / 'design.json', summary)
    if args.json:
        common.print_json(summary)
        return 0 if result.kp is not None else 1     # as the text: nothing chosen is a failure
    if result.kp is None:
        print('no nominal-feasible gain pair on this grid: nothing to choose')
        return 1
    print(f'robust design over {summary["nominal_feasible_count"]} nominal-feasible grid points x {result.samples} samples')
    print(f'chosen gains: kp = {result.kp:g} V/m, kd = {result.kd:g} V*s/m')
    print(f'share of samples meeting the spec: {100 * result.best_share:.1f} %; nominal Ts = '
          f'{result.nominal_settling_time:.4f} s, OS = {result.nominal_overshoot:.3f} %')
    print(f'robust feasible region (all samples meet the spec): {summary["robust_feasible_count"]} grid points '
          f'(nominal: {summary["nominal_feasible_count"]})')
    print(f'wrote {out}/design.json and {summary["figure"]}')
    return 0
