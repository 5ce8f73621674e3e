"""`flexcart model`: the open-loop model, G1 = X_last/Va and G2 = s G1, and what its poles mean.

The facts are computed by `modelfacts.model_facts` (a library function, also used by the report); this
module only adds the command line and the text layout.
"""
from __future__ import annotations

import math

from .common import add_plant_args, plant_from_args, print_json
from flexcart_core.errors import FlexcartError
from flexcart_core.modelfacts import model_facts


def register(sub) -> None:
    from flexcart_core.model import SEED_INTERPRETATIONS
    p = sub.add_parser('model', help='open-loop G1, G2: coefficients, poles, zeros, velocity step metrics',
                       description='Open-loop transfer functions G1 = X_last/Va (m/V) and G2 = s*G1 '
                                   '((m/s)/V) from the parameters (or the seed\'s printed G1), their poles '
                                   'and zeros, the stepinfo of the velocity step response, the dominant pole, '
                                   'energy dissipation and the comparison with the seed\'s coefficients.')
    add_plant_args(p)
    p.add_argument('--interpretation', choices=list(SEED_INTERPRETATIONS), default='physical',
                   help="reading of the parameters for the derived plant (default 'physical'; 'seed' = the "
                        "passive cart's friction B2 left out, which reproduces the seed's G1)")
    p.add_argument('--symbolic', action='store_true',
                   help='also derive G1 as a formula in the parameters with sympy (1-3 carts)')
    p.set_defaults(func=run)


def run(args) -> int:
    from flexcart_core import model
    plant = plant_from_args(args)
    if plant.source == 'seed' and args.interpretation != 'physical':
        raise FlexcartError('--interpretation applies to the derived plant, not --plant seed')
    num, den = plant.num, plant.den
    if plant.source == 'derived' and args.interpretation != 'physical':
        num, den = model.g1_coefficients(plant.params, args.interpretation)
    facts = model_facts(num, den, plant.params, plant.source, args.interpretation)
    if args.symbolic:
        if plant.params.n_carts > 3:
            raise FlexcartError('--symbolic: the sympy derivation is offered for 1 to 3 carts')
        from flexcart_core import symbolic
        d = symbolic.derive(plant.params.n_carts)
        facts['symbolic'] = {'G1': str(d.G1), 'num_monic': [str(c) for c in d.num_monic],
                             'den_monic': [str(c) for c in d.den_monic],
                             'text': symbolic.formula_text(plant.params.n_carts)}
    if args.json:
        print_json(facts)
    else:
        print(summary_text(facts))
    return 0


def _fmt_complex(p) -> str:
    re, im = p
    if im == 0:
        return f'{re:.6g}'
    return f'{re:.6g} {"+" if im > 0 else "-"} {abs(im):.6g}j'


def _poly_text(c) -> str:
    return '[' + ', '.join(f'{v:.8g}' for v in c) + ']'


def summary_text(f: dict) -> str:
    src = f['plant'] + (f" ({f['interpretation']})" if f['interpretation'] not in (None, 'physical') else '')
    carts = f"{f['n_carts']} cart{'s' if f['n_carts'] != 1 else ''}"
    lines = [f"Open-loop model, {carts}, plant: {src}",
             f"G1 = X{f['n_carts']}/Va (m/V):   num {_poly_text(f['G1']['num'])}",
             f"                       den {_poly_text(f['G1']['den'])}",
             f"G2 = s*G1 ((m/s)/V):  den {_poly_text(f['G2']['den'])}  (same numerator)",
             '', 'Poles of G1 (G2 has the same poles without the one at 0):']
    for r in f['pole_details_G1']:
        p = r['pole']
        extra = '' if r['role'] == 'rigid-body' else \
            f"  tau = 1/|Re| = {r['time_constant']:.4g} s, wn = {r['natural_frequency']:.4g} rad/s, zeta = {r['damping_ratio']:.3g}"
        lines.append(f"  {_fmt_complex(p):>28}  {r['role']}{extra}")
    lines.append('Zeros of G1 and G2: ' + (', '.join(_fmt_complex(z) for z in f['zeros_G1']) or 'none'))
    d = f['dominant_pole']
    lines += ['', f"Dominant pole (sets the settling time): {_fmt_complex(d['pole'])}, time constant "
              f"{d['time_constant']:.4g} s, 4/|Re| = {d['settling_time_2pct_estimate']:.4g} s (2 % envelope)"]
    si = f['G2_stepinfo']
    lines.append(f"Velocity step response (G2, 1 V step): final value {f['G2_dc_gain']:.6g} m/s")

    def num_or_nan(v, fmt):
        return 'NaN' if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)
    lines.append(f"  RiseTime {num_or_nan(si['RiseTime'], '.4g')} s, SettlingTime {num_or_nan(si['SettlingTime'], '.4g')} s, "
                 f"Overshoot {num_or_nan(si['Overshoot'], '.4g')} %, Peak {num_or_nan(si['Peak'], '.5g')} m/s "
                 f"at {num_or_nan(si['PeakTime'], '.4g')} s")
    e = f['energy']
    lines += ['', 'Energy: ' + ('every pole except the rigid-body pole at 0 has Re < 0: all modes dissipate energy; '
                                'the 0 pole is the free translation (marginal, stores no energy).'
                                if e['dissipative_except_rigid_body'] else
                                f"{e['unstable_poles']} pole(s) with Re >= 0 do not dissipate energy.")]
    if f['seed_G1_rel_error'] is not None:
        errs = ', '.join(f'{k} {v:+.2e}' for k, v in f['seed_G1_coefficient_errors'].items())
        lines += ['', f"Against the seed's G1: max relative coefficient error {f['seed_G1_rel_error']:.3g} ({errs})"]
    if f['seed_interpretations']:
        lines.append('Readings of the parameters vs the seed (max rel. error; * = within the seed\'s print precision):')
        for r in f['seed_interpretations']:
            lines.append(f"  {'*' if r['within_print_precision'] else ' '} {r['interpretation']:<24} {r['max_rel_error']:.2e}  "
                         f"{r['description']}")
    if 'symbolic' in f:
        lines += ['', f['symbolic']['text']]
    return '\n'.join(lines)
