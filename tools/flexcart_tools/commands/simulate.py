"""`flexcart simulate`: closed-loop step of the PD on the passive cart, linear or rig fidelity."""
from __future__ import annotations

import math

from . import common
from flexcart_core.errors import FlexcartError


def register(sub) -> None:
    p = sub.add_parser(
        'simulate', help='closed-loop step simulation (linear loop or the rig)',
        description='Simulate a setpoint step of the passive cart under the PD: positions of the carts, '
                    'control voltage, motor current and power over time; stepinfo, peak current and power, '
                    'and whether the +-5 V supply or the 1 A recommended current were exceeded. '
                    "--fidelity linear is the continuous linear loop; --fidelity rig is the plant node's "
                    'discrete rig (exact ZOH, D/A and encoder quantization, saturation, end stops) with '
                    'the discrete PD in the node graph\'s lockstep timing.')
    common.add_controller_args(p)
    common.add_reference_args(p, setpoint_default=0.1)
    p.add_argument('--rate-limit', type=float, metavar='M_PER_S', help='reference rate limit (m/s)')
    p.add_argument('--prefilter-tau', type=float, metavar='S', help='reference prefilter time constant (s)')
    common.add_rate_args(p)
    common.add_params_args(p)
    common.add_json_arg(p)
    p.add_argument('--duration', type=float, default=10.0, help='simulated time (s, default 10)')
    p.add_argument('--fidelity', choices=['linear', 'rig'], default='linear', help="'linear' (default) or 'rig'")
    p.add_argument('--initial-position', type=float, default=0.0,
                   help='start position of every cart (m from the centre of the travel, default 0)')
    p.add_argument('--encoder-noise', type=float, default=0.0, help='encoder noise std (counts, rig only)')
    p.add_argument('--seed', type=int, help='noise seed (rig only)')
    p.add_argument('--out', metavar='DIR', help='write simulate.png (and simulate.json) into DIR')
    p.set_defaults(func=run)


def run(args) -> int:
    from flexcart_core.simulate import simulate
    from ..plots.signals import write_result_figure

    common.check_controller_args(args)
    common.check_reference_args(args)
    for name in ('rate_limit', 'prefilter_tau'):
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise FlexcartError(f'--{name.replace("_", "-")} must be > 0, got {v}')
    common.check_rates(args)
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise FlexcartError(f'--duration must be > 0 s, got {args.duration}')
    if args.duration * args.plant_rate > 5e7:
        raise FlexcartError('--duration x --plant-rate is over 5e7 samples; shorten the run')
    if not (math.isfinite(args.encoder_noise) and args.encoder_noise >= 0):
        raise FlexcartError(f'--encoder-noise must be >= 0 counts, got {args.encoder_noise}')
    common.check_run_length(args)
    common.check_seed(args.seed)
    out = common.make_out_dir(args.out) if args.out else None
    params = common.params_from_args(args)
    half = 0.5 * params.travel
    if not (math.isfinite(args.initial_position) and abs(args.initial_position) <= half):
        raise FlexcartError(f'--initial-position must be within +-{half:g} m (the end stops)')
    result = simulate(params, args.kp, args.kd, setpoint=args.setpoint, duration=args.duration,
                      fidelity=args.fidelity, tau=args.tau, pd_form=args.pd_form,
                      plant_rate=args.plant_rate, controller_rate=args.controller_rate,
                      derivative_on=args.derivative_on, initial_position=args.initial_position,
                      rate_limit=args.rate_limit, prefilter_tau=args.prefilter_tau,
                      encoder_noise=args.encoder_noise, rng_seed=args.seed)
    summary = result.summary()
    if out is not None:
        fig = out / 'simulate.png'
        write_result_figure(result, fig)
        summary['figure'] = str(fig)
        common.write_json(out / 'simulate.json', summary)
    if args.json:
        common.print_json(summary)
        return 0
    _print_human(summary)
    return 0


def _fmt(v, unit='', digits=4):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return 'n/a'
    return f'{v:.{digits}g}{unit}'


def _print_human(s: dict) -> None:
    st = s['settings']
    print(f"{s['fidelity']} fidelity, Kp = {st['kp']:g} V/m, Kd = {st['kd']:g} V*s/m, tau = {st['tau']:g} s, "
          f"{st['pd_form']}, derivative on {st['derivative_on']}")
    print(f"step {s['setpoint']:g} m over {s['duration']:g} s ({s['samples']} samples)")
    info = s['stepinfo']
    print('passive cart stepinfo:')
    for key, unit in (('RiseTime', ' s'), ('SettlingTime', ' s'), ('Overshoot', ' %'), ('Undershoot', ' %'),
                      ('Peak', ' m'), ('PeakTime', ' s'), ('SettlingMin', ' m'), ('SettlingMax', ' m')):
        print(f'  {key:13s} {_fmt(info[key], unit)}')
    print(f"steady-state error {_fmt(100 * s['sse'] if s['sse'] is not None else None, ' %')} of the step")
    print(f"peak PD output {_fmt(s['peak_command'], ' V')}, peak motor voltage {_fmt(s['peak_voltage'], ' V')}: "
          + (f"exceeds the +-{s['voltage_limit']:g} V supply" if s['saturated'] else 'within the supply'))
    print(f"peak current {_fmt(s['peak_current'], ' A')}: "
          + (f"over the {s['max_current']:g} A recommended maximum" if s['over_current']
             else f"within the {s['max_current']:g} A recommended maximum"))
    print(f"peak power {_fmt(s['peak_power'], ' W')}")
    if s['reached_end_stop']:
        print('a cart reached an end stop')
    if s.get('figure'):
        print(f"figure: {s['figure']}")
