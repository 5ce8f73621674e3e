"""`flexcart closed-loop --kp KP --kd KD`: the PD loop's poles, stability, stepinfo, SSE, spec check."""
from __future__ import annotations

import math

from . import common
from flexcart_core.closedloop import closed_loop
from flexcart_core.spec import SPEC_OVERSHOOT, SPEC_SETTLING_TIME, SPEC_SSE
from flexcart_core.errors import FlexcartError


def register(sub) -> None:
    p = sub.add_parser('closed-loop', help='closed-loop poles, stability, stepinfo, SSE and spec check of a PD gain pair',
                       description='Close the loop around G1 with the PD (unity feedback on the controlled cart) '
                                   'and report stability, poles, the unit-step stepinfo, the steady-state error '
                                   '(final value theorem) and the three requirements.')
    common.add_controller_args(p)
    common.add_plant_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    common.check_controller_args(args, tau_zero=True)
    plant = common.plant_from_args(args)
    try:
        loop = closed_loop(plant.num, plant.den, args.kp, args.kd, args.tau, args.pd_form)
    except ValueError as exc:   # e.g. a pole so near the axis that the step response is endless
        raise FlexcartError(f'closed loop Kp={args.kp:g}, Kd={args.kd:g}: {exc}') from None
    result = {
        'kp': loop.kp, 'kd': loop.kd, 'tau': loop.tau, 'pd_form': loop.form, 'plant': plant.source,
        'stable': loop.stable,
        'poles': [[float(p.real), float(p.imag)] for p in loop.poles],
        'closed_loop': {'num': loop.num.tolist(), 'den': loop.den.tolist()},
        'stepinfo': loop.stepinfo,
        'sse': loop.sse,
        'meets_spec': loop.meets_spec,
    }
    if args.json:
        common.print_json(result)
        return 0
    print(f'PD {loop.form}: Kp = {loop.kp:g} V/m, Kd = {loop.kd:g} V*s/m, tau = {loop.tau:g} s  (plant: {plant.source})')
    print(f'stable: {"yes" if loop.stable else "no"}')
    print('closed-loop poles:')
    for p in sorted(loop.poles, key=lambda z: (z.real, z.imag)):
        print(f'  {p.real: .6g} {"+" if p.imag >= 0 else "-"} {abs(p.imag):.6g}j')
    if not loop.stable:
        print('stepinfo: NaN (unstable loop); sse: undefined (final value theorem does not apply)')
        return 0
    si = loop.stepinfo
    print('stepinfo (unit step, passive cart position):')
    for key in ('RiseTime', 'SettlingTime', 'PeakTime'):
        v = si[key]
        print(f'  {key:13s} {v:.6g} s' if math.isfinite(v) else f'  {key:13s} {v}')
    for key in ('Overshoot', 'Undershoot'):
        print(f'  {key:13s} {si[key]:.6g} %')
    for key in ('SettlingMin', 'SettlingMax', 'Peak'):
        print(f'  {key:13s} {si[key]:.6g}')
    print(f'sse (final value theorem): {loop.sse:.6g}')
    ms = loop.meets_spec
    mark = lambda ok: 'ok' if ok else 'FAILS'
    print(f'meets spec: settling < {SPEC_SETTLING_TIME:g} s {mark(ms["settling"])}, '
          f'overshoot < {SPEC_OVERSHOOT:g} % {mark(ms["overshoot"])}, |sse| < {SPEC_SSE:g} {mark(ms["sse"])}')
    return 0
