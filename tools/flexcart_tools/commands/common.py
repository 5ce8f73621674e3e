"""Arguments and plant selection shared by the analysis commands."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from flexcart_core.errors import FlexcartError


def add_plant_args(parser, carts: bool = True) -> None:
    parser.add_argument('--params', metavar='FILE', help='rig parameters YAML (default: the shipped rig.yaml)')
    parser.add_argument('--plant', choices=['derived', 'seed'], default='derived',
                        help="'derived': G1 built from the parameters (default); 'seed': the seed's printed G1")
    if carts:
        parser.add_argument('--carts', type=int, metavar='N',
                            help='number of carts in the chain (default: as in the parameters file; the rig has 2)')
    parser.add_argument('--json', action='store_true', help='print one JSON object on stdout')


@dataclass
class Plant:
    """The plant an analysis command works on."""
    num: np.ndarray   # G1 numerator, highest power first
    den: np.ndarray   # G1 denominator, monic
    params: object    # RigParams (always loaded: voltage limit, etc.)
    source: str       # 'derived' or 'seed'

    @property
    def tf(self):
        import control
        return control.tf(self.num, self.den)


def plant_from_args(args) -> Plant:
    from flexcart_core import model
    from flexcart_core.params import load_params
    carts = getattr(args, 'carts', None)
    if carts is not None and carts < 1:
        raise FlexcartError(f'--carts must be >= 1, got {carts}')
    params = load_params(getattr(args, 'params', None), n_carts=carts)
    if getattr(args, 'plant', 'derived') == 'seed':
        if params.n_carts != 2:
            raise FlexcartError("--plant seed is the seed's 2-cart G1; it cannot be combined with --carts other than 2")
        return Plant(np.array(model.SEED_G1_NUM, float), np.array(model.SEED_G1_DEN, float), params, 'seed')
    num, den = model.g1_coefficients(params)
    return Plant(num, den, params, 'derived')


def to_jsonable(value):
    """numpy scalars/arrays, complex numbers and NaN made JSON-safe (NaN -> null)."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, complex) or isinstance(value, np.complexfloating):
        return [to_jsonable(float(value.real)), to_jsonable(float(value.imag))]
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


def print_json(obj) -> None:
    print(json.dumps(to_jsonable(obj), indent=2, allow_nan=False))


def check_finite(name: str, value: float) -> float:
    if value is None or not math.isfinite(value):
        raise FlexcartError(f'{name} must be a finite number, got {value}')
    return value
