"""The facts `flexcart model` prints and the report shows for G1 = num/den: coefficients, poles,
zeros, the velocity step response (G2), the dominant pole, energy dissipation and the comparison
with the seed's printed G1. A library function: the model command and the report import it.
"""
from __future__ import annotations

import numpy as np

from .errors import FlexcartError


def _pairs(values) -> list[list[float]]:
    return [[float(np.real(z)), float(np.imag(z))] for z in values]


def model_facts(num, den, params, source: str = 'derived', interpretation: str = 'physical') -> dict:
    """Everything `flexcart model` reports for G1 = num/den (monic den, trailing 0)."""
    from . import model
    from .stepinfo import lti_stepinfo
    num = np.asarray(num, float)
    den = np.asarray(den, float)
    if den[-1] != 0.0:
        raise FlexcartError('G1 must have its rigid-body pole at s = 0 (last denominator coefficient 0)')
    num_g2, den_g2 = num, den[:-1]
    poles_g1, poles_g2 = model.roots_of(den), model.roots_of(den_g2)
    zeros = model.roots_of(num) if num.size > 1 else np.array([], dtype=complex)
    energy = model.energy_dissipation(poles_g1)
    facts = {
        'plant': source,
        'interpretation': interpretation if source == 'derived' else None,
        'n_carts': params.n_carts,
        'G1': {'num': num, 'den': den},
        'G2': {'num': num_g2, 'den': den_g2},
        'poles_G1': _pairs(poles_g1), 'zeros_G1': _pairs(zeros),
        'poles_G2': _pairs(poles_g2), 'zeros_G2': _pairs(zeros),
        'pole_details_G1': [dict(r, pole=[r['pole'].real, r['pole'].imag]) for r in model.pole_report(poles_g1)],
        'G2_dc_gain': float(num_g2[-1] / den_g2[-1]),
        'G2_stepinfo': lti_stepinfo(num_g2, den_g2),
        'dominant_pole': None,
        'energy': {
            'every_pole_dissipates': energy['all_dissipative'],
            'dissipative_except_rigid_body': energy['dissipative_except_rigid_body'],
            'rigid_body_poles': energy['rigid_body_poles'],
            'unstable_poles': energy['unstable_poles'],
            'note': 'Re(p) < 0: the mode\'s energy decays as exp(2 Re(p) t); the pole at 0 of G1 is the free '
                    'rigid-body translation: marginal, it stores no energy (no spring to ground).',
        },
        'seed_G1_rel_error': None,
        'seed_G1_coefficient_errors': None,
        'seed_interpretations': None,
    }
    dom = model.dominant_pole(poles_g2)
    facts['dominant_pole'] = {'pole': [dom['pole'].real, dom['pole'].imag], 'time_constant': dom['time_constant'],
                              'settling_time_2pct_estimate': dom['settling_time_2pct'],
                              'oscillatory': dom['oscillatory'], 'damped_frequency': dom['damped_frequency']}
    if params.n_carts == 2:
        seed_num, seed_den = np.array(model.SEED_G1_NUM), np.array(model.SEED_G1_DEN)
        errors = {}
        for label, d, s in zip(['b1', 'b0', 'a4', 'a3', 'a2', 'a1'], list(num) + list(den[1:-1]),
                               list(seed_num) + list(seed_den[1:-1])):
            errors[label] = float((d - s) / abs(s))
        if len(num) == 2 and len(den) == 6:
            facts['seed_G1_coefficient_errors'] = errors
            facts['seed_G1_rel_error'] = max(abs(e) for e in errors.values())
        facts['seed_interpretations'] = [
            {'interpretation': r['interpretation'], 'description': r['description'],
             'max_rel_error': r['max_rel_error'], 'within_print_precision': r['within_print_precision'],
             'rel_errors': {k: c['rel_error'] for k, c in r['coefficients'].items()}}
            for r in model.seed_interpretation_table(params)]
    return facts
