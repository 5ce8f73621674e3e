"""`flexcart scan`: the (Kp, Kd) gain plane, batched: stability, settling, overshoot, damping, SSE."""
from __future__ import annotations

import time
from pathlib import Path

from . import common
from flexcart_core.errors import FlexcartError
from flexcart_core.scan.grid import DEFAULT_KD, DEFAULT_KP

def register(sub) -> None:
    p = sub.add_parser('scan', help='batched scan of the (Kp, Kd) plane: stability, settling time, overshoot, feasible region',
                       description='Scan the gain plane for the PD loop: stability, exact 2 %% settling time, overshoot, '
                                   'damping ratio of the dominant poles and steady-state error on every grid point; '
                                   'writes scan.json, scan.npz and figures to --out.')
    common.add_grid_args(p)
    p.add_argument('--out', metavar='DIR', default='flexcart-scan', help='output folder (default ./flexcart-scan)')
    p.add_argument('--no-figures', action='store_true', help='skip the PNG figures (json and npz only)')
    common.add_controller_args(p, gains=None)
    common.add_plant_args(p)
    common.add_backend_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    common.check_controller_args(args, gains=False, tau_zero=True)
    kp = common.grid_from_args(args.kp, DEFAULT_KP, '--kp')
    kd = common.grid_from_args(args.kd, DEFAULT_KD, '--kd')
    common.check_grid_size(kp.size, kd.size)
    plant = common.plant_from_args(args)
    from flexcart_core.cluster import TASK_ROWS, scan_tasks
    from flexcart_core.scan import scan_gain_plane
    with common.backend_from_args(args) as backend:
        cpu0 = time.process_time()
        wall0 = time.perf_counter()
        result = scan_gain_plane(plant.num, plant.den, kp, kd, args.tau, args.pd_form, backend=backend,
                                 progress=common.progress_from_args(args, len(scan_tasks(kp.size * kd.size, TASK_ROWS)), 'scan'))
        cpu = time.process_time() - cpu0
        wall = time.perf_counter() - wall0
        workers = backend.workers
    try:
        summary, files = write_scan_outputs(result, args.out, {'plant': plant.source, 'cpu_time_s': cpu, 'wall_time_s': wall,
                                                     'backend': backend.name, 'workers': workers},
                                            figures=not args.no_figures)
    except OSError as exc:
        raise FlexcartError(f'cannot write to --out {args.out}: {exc.strerror or exc}') from None
    out = args.out
    summary['files'] = files
    if args.json:
        common.print_json(summary)
        return 0
    best = summary['best_feasible']
    print(f'gain-plane scan ({plant.source} plant, PD {args.pd_form}, tau = {args.tau:g} s): '
          f'{kp.size} Kp x {kd.size} Kd = {kp.size * kd.size} points in '
          + (f'{cpu:.3f} s CPU' if backend.name == 'serial' else f'{wall:.3f} s on {workers} Dask workers'))
    print(f'stable: {summary["stable_count"]} points; feasible (Ts < 5 s, OS < 10 %, |SSE| < 5 %): '
          f'{summary["feasible_count"]} points')
    if best:
        kpr, kdr = summary['feasible_kp_range'], summary['feasible_kd_range']
        print(f'feasible Kp {kpr["min"]:g} .. {kpr["max"]:g} V/m, Kd {kdr["min"]:g} .. {kdr["max"]:g} V*s/m')
        print(f'best feasible (shortest settling): Kp = {best["kp"]:g}, Kd = {best["kd"]:g}: '
              f'Ts = {best["settling_time"]:.4f} s, OS = {best["overshoot"]:.3f} %')
    else:
        print('no feasible point on this grid')
    print(f'wrote {Path(out) / "scan.json"}, scan.npz' + ('' if args.no_figures else ' and figures'))   # --out '': ./
    return 0


def write_scan_outputs(result, out_dir, extra: dict | None = None, figures: bool = True):
    """scan.json (summary + extra), scan.npz and the PNG figures in out_dir.

    Returns (summary dict as written, {name: path})."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = result.summary()
    summary.update(extra or {})
    common.write_json(out / 'scan.json', summary)
    result.save_npz(out / 'scan.npz')
    files = {'json': str(out / 'scan.json'), 'npz': str(out / 'scan.npz')}
    if figures:
        from ..plots.scan import scan_figures
        files.update(scan_figures(result, out))
    return summary, files
