"""The rig's parameters: one dataclass, loaded from one YAML file and validated at the edge.

Everything downstream (model, rig, design tools, plant node) trusts a `RigParams`; the
checks live here. Units are SI (kg, m, s, N, V, A). Cart index 0 is the active cart, the
last index the controlled passive cart.
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
import reprlib
import stat
from dataclasses import dataclass
from pathlib import Path

import yaml


class ParamsError(ValueError):
    """A parameters file or value is invalid; the message is one line naming the key."""


# name -> (kind, constraint). kind: 'list' (per-cart / per-coupling floats), 'float', 'int'.
# constraint: 'pos' (> 0), 'nonneg' (>= 0).
_SPEC: dict[str, tuple[str, str]] = {
    'masses': ('list', 'pos'),
    'cart_friction': ('list', 'nonneg'),
    'spring_stiffness': ('list', 'pos'),
    'spring_damping': ('list', 'nonneg'),
    'pinion_radius': ('float', 'pos'),
    'gear_ratio': ('float', 'pos'),
    'torque_constant': ('float', 'pos'),
    'backemf_constant': ('float', 'pos'),
    'armature_resistance': ('float', 'pos'),
    'armature_inductance': ('float', 'pos'),
    'motor_friction': ('float', 'nonneg'),
    'motor_inertia': ('float', 'nonneg'),
    'travel': ('float', 'pos'),
    'encoder_resolution': ('float', 'pos'),
    'encoder_bits': ('int', 'pos'),
    'dac_bits': ('int', 'pos'),
    'dac_range': ('float', 'pos'),
    'amplifier_gain': ('float', 'pos'),
    'voltage_limit': ('float', 'pos'),
    'max_current': ('float', 'pos'),
}


# What no rig has, refused before it reaches a node: the plant sends counts as int32
# (EncoderCounts.counts), and a D/A's step is 2 dac_range / 2^dac_bits.
_MAXIMA: dict[str, tuple[float, str]] = {
    'encoder_bits': (32, 'EncoderCounts carries each counter as an int32'),
    'dac_bits': (32, 'no D/A converter has more bits'),
    'dac_range': (100.0, 'no lab D/A outputs more; the Q8 outputs +-10 V'),
}

# The file's maximum size: the shipped rig.yaml has 1.5 KB; /dev/zero would be read forever.
MAX_FILE_BYTES = 1 << 20


class _Loader(getattr(yaml, 'CSafeLoader', yaml.SafeLoader)):
    """libyaml's safe loader when PyYAML has it (the PyPI wheels do): the same documents and
    errors, ~10x faster to parse (every node parses this file at start-up); numbers in exponent
    notation are numbers, as in YAML 1.2 and rcl's parser (YAML 1.1 reads 1e-4 and 1.0e300 as
    text)."""


def _mapping_without_repeats(loader, node):
    # A key given twice was silently the last one: a file that says masses twice is refused.
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            repeated = key in seen
            seen.add(key)
        except TypeError:                 # a list or a mapping as a key: refused as unknown later
            continue
        if repeated:
            name = key if isinstance(key, str) else _SHOWN.repr(key)
            raise ParamsError(f'parameter {name[:60]}: given twice (line {key_node.start_mark.line + 1})')
    return loader.construct_mapping(node, deep=True)


_Loader.add_constructor('tag:yaml.org,2002:map', _mapping_without_repeats)
_Loader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$'),
    list('-+0123456789.'))


@dataclass(frozen=True)
class RigParams:
    masses: tuple[float, ...]
    cart_friction: tuple[float, ...]
    spring_stiffness: tuple[float, ...]
    spring_damping: tuple[float, ...]
    pinion_radius: float
    gear_ratio: float
    torque_constant: float
    backemf_constant: float
    armature_resistance: float
    armature_inductance: float
    motor_friction: float
    motor_inertia: float
    travel: float
    encoder_resolution: float
    encoder_bits: int
    dac_bits: int
    dac_range: float
    amplifier_gain: float
    voltage_limit: float
    max_current: float

    @property
    def n_carts(self) -> int:
        return len(self.masses)

    @property
    def command_range(self) -> float:
        """The most a command may ask at the motor (V): the D/A's full scale times the amplifier's
        gain (a command is in motor volts; the D/A is written v / amplifier_gain)."""
        return self.dac_range * self.amplifier_gain

    def replace(self, **changes) -> 'RigParams':
        """A validated copy with some values changed (e.g. a Monte Carlo sample)."""
        merged = dataclasses.asdict(self)
        merged.update(changes)
        return params_from_dict(merged)

    def as_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self).items()}


# A value in a message: its start only (a file of nested aliases has a 9^9-element value).
_SHOWN = reprlib.Repr()
_SHOWN.maxlevel, _SHOWN.maxlist, _SHOWN.maxstring, _SHOWN.maxother = 1, 6, 60, 60


def _check_number(key: str, value, kind: str, constraint: str, where: str = ''):
    label = f'{key}{where}'
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParamsError(f'parameter {label!s}: expected a number, got {type(value).__name__} {_SHOWN.repr(value)}')
    if kind == 'int':
        if isinstance(value, float) and not value.is_integer():
            raise ParamsError(f'parameter {label}: expected an integer, got {value!r}')
        value = int(value)
    else:
        try:
            value = float(value)
        except OverflowError:             # an integer of hundreds of digits
            value = math.inf
        if not math.isfinite(value):
            raise ParamsError(f'parameter {label}: must be finite, got {value!r}')
    if constraint == 'pos' and not value > 0:
        raise ParamsError(f'parameter {label}: must be > 0, got {value!r}')
    if constraint == 'nonneg' and not value >= 0:
        raise ParamsError(f'parameter {label}: must be >= 0, got {value!r}')
    return value


def params_from_dict(data: dict) -> RigParams:
    """Validate a mapping of parameter name -> value into a RigParams."""
    if not isinstance(data, dict):
        raise ParamsError(f'parameters must be a mapping of name: value, got {type(data).__name__}')
    unknown = sorted(map(str, set(data) - set(_SPEC)))     # keys may be numbers, null, ...
    if unknown:
        raise ParamsError(f'unknown parameter {_SHOWN.repr(unknown[0])[1:-1]} (known: {", ".join(_SPEC)})')
    missing = [k for k in _SPEC if k not in data]
    if missing:
        raise ParamsError(f'missing parameter {missing[0]}')
    values = {}
    for key, (kind, constraint) in _SPEC.items():
        raw = data[key]
        if kind == 'list':
            if not isinstance(raw, (list, tuple)) or len(raw) == 0 and key == 'masses':
                raise ParamsError(f'parameter {key}: expected a non-empty list of numbers, got {_SHOWN.repr(raw)}')
            values[key] = tuple(_check_number(key, v, 'float', constraint, f'[{i}]')
                                for i, v in enumerate(raw))
        else:
            values[key] = _check_number(key, raw, kind, constraint)
    n = len(values['masses'])
    if len(values['cart_friction']) != n:
        raise ParamsError(f'parameter cart_friction: needs {n} values (one per cart), got {len(values["cart_friction"])}')
    for key in ('spring_stiffness', 'spring_damping'):
        if len(values[key]) != n - 1:
            raise ParamsError(f'parameter {key}: needs {n - 1} values (one per coupling of {n} carts), '
                              f'got {len(values[key])}')
    if values['voltage_limit'] > values['dac_range'] * values['amplifier_gain']:
        raise ParamsError('parameter voltage_limit: exceeds dac_range * amplifier_gain, the most the '
                          'D/A and amplifier can deliver')
    for key, (limit, why) in _MAXIMA.items():
        if values[key] > limit:
            raise ParamsError(f'parameter {key}: must be <= {limit:g}, got {values[key]!r} ({why})')
    return RigParams(**values)


def default_params_path() -> Path:
    """The shipped rig.yaml: package data of flexcart_core (config/rig.yaml next to this module)."""
    path = Path(__file__).resolve().parent / 'config' / 'rig.yaml'
    if not path.is_file():
        raise ParamsError(f'default parameters file {path} is missing (flexcart_core installed without its data)')
    return path


def load_params(path: str | os.PathLike | None = None, n_carts: int | None = None) -> RigParams:
    """Load and validate a parameters YAML (the shipped rig.yaml when path is None).

    n_carts, when given, extends or checks the chain: a 2-cart file is extended to N carts by
    repeating the passive cart and the last coupling (the way a chain is built on the bench).
    """
    path = Path(path) if path is not None else default_params_path()
    try:
        # A FIFO without a writer blocks at open, /dev/zero never ends: only a file is read.
        if not stat.S_ISREG(path.stat().st_mode):
            raise ParamsError(f'parameters file {path} is not a regular file')
        with open(path, 'rb') as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ParamsError(f'parameters file {path} does not exist') from None
    except OSError as exc:
        raise ParamsError(f'parameters file {path} cannot be read: {exc.strerror}') from None
    if len(raw) > MAX_FILE_BYTES:
        raise ParamsError(f'parameters file {path} is larger than 1 MiB: not a rig parameters file')
    try:
        text = raw.decode('utf-8')
    except UnicodeDecodeError as exc:
        raise ParamsError(f'parameters file {path} is not UTF-8 text (byte {exc.start})') from None
    try:
        data = yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}' if mark is not None else ''
        raise ParamsError(f'parameters file {path} is not valid YAML{where}') from None
    if data is None:
        raise ParamsError(f'parameters file {path} is empty')
    try:
        params = params_from_dict(data)
    except ParamsError as exc:
        raise ParamsError(f'{path}: {exc}') from None
    if n_carts is not None:
        params = with_n_carts(params, n_carts)
    return params


def with_n_carts(params: RigParams, n_carts: int) -> RigParams:
    """A chain of n_carts: extra carts copy the last cart, extra couplings the last coupling."""
    # bool is an int subclass: True would silently mean a 1-cart chain.
    if isinstance(n_carts, bool) or not isinstance(n_carts, int) or n_carts < 1:
        raise ParamsError(f'carts: must be an integer >= 1, got {n_carts!r}')
    n = params.n_carts
    if n_carts == n:
        return params
    if n_carts < n:
        return params.replace(masses=params.masses[:n_carts], cart_friction=params.cart_friction[:n_carts],
                              spring_stiffness=params.spring_stiffness[:n_carts - 1],
                              spring_damping=params.spring_damping[:n_carts - 1])
    extra = n_carts - n
    if n == 1:
        raise ParamsError('carts: a 1-cart file has no coupling to repeat; list the springs in the file')
    return params.replace(
        masses=params.masses + (params.masses[-1],) * extra,
        cart_friction=params.cart_friction + (params.cart_friction[-1],) * extra,
        spring_stiffness=params.spring_stiffness + (params.spring_stiffness[-1],) * extra,
        spring_damping=params.spring_damping + (params.spring_damping[-1],) * extra,
    )
