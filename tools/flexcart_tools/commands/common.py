"""The arguments the commands share, each defined and validated once, and the plant selection.

Groups: the PD controller (--kp/--kd, --tau, the PD form), the plant (--params, --carts,
--plant), the rates of the node graph (--plant-rate, --controller-rate), the gain grid
(--kp/--kd MIN MAX N) and the Monte Carlo (--samples, --seed, --uncertainty).
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

import numpy as np

from flexcart_core.pd import DEFAULT_TAU, PD_FORMS, controller_divisor
from flexcart_core.scan.grid import DEFAULT_KD, DEFAULT_KP, grid
from flexcart_core import cluster
from flexcart_core.errors import FlexcartError

MIN_TAU = 1e-5              # s: the PD node's least derivative filter time constant
MAX_CARTS = 100             # the plant node's most carts
MAX_TF_CARTS = 12           # carts of a chain whose transfer function keeps its poles (checked up to 12)
MAX_GRID_POINTS = 20_000_000   # gain pairs of one scan or design grid
MAX_SEED = 2**32 - 1


def check_finite(name: str, value: float) -> float:
    if value is None or not math.isfinite(value):
        raise FlexcartError(f'{name} must be a finite number, got {value}')
    return value


# ------------------------------------------------------------------------------ the PD controller

def add_gain_args(parser, required: bool = True, help_suffix: str = '') -> None:
    """--kp and --kd: required, or optional and then given together or not at all."""
    parser.add_argument('--kp', type=float, required=required, help=f'proportional gain, V/m{help_suffix}')
    parser.add_argument('--kd', type=float, required=required, help=f'derivative gain, V*s/m{help_suffix}')


def add_controller_args(parser, gains: str | None = 'required', form_flag: str = '--pd-form') -> None:
    """The gains ('required', 'optional' or None: not asked), --tau and the PD form (`form_flag`:
    --pd-form, or --form for `flexcart report`)."""
    if gains:
        add_gain_args(parser, required=gains == 'required', help_suffix='' if gains == 'required' else ' (with the other gain)')
    parser.add_argument('--tau', type=float, default=DEFAULT_TAU,
                        help=f'derivative filter time constant, s (default {DEFAULT_TAU:g})')
    parser.add_argument(form_flag, choices=PD_FORMS, default=PD_FORMS[0],
                        help="'filtered-derivative': Kp + Kd s/(tau s+1) (default); 'filtered-pd': (Kp + Kd s)/(tau s+1)")


def check_gains(args) -> None:
    """Finite gains, both or neither."""
    if (args.kp is None) != (args.kd is None):
        raise FlexcartError('--kp and --kd go together')
    if args.kp is not None:
        check_finite('--kp', args.kp)
        check_finite('--kd', args.kd)


def check_node_gains(args) -> None:
    """Gains within the PD node's ranges, where the discrete PD runs with rungs that have no
    supply limit (ladder, report): Kp 1e9 overflowed a float there (an internal error)."""
    from flexcart_core.pd import KD_RANGE, KP_RANGE
    for flag, value, (lo, hi) in (('--kp', args.kp, KP_RANGE), ('--kd', args.kd, KD_RANGE)):
        if value is not None and not lo <= value <= hi:
            raise FlexcartError(f'{flag} must be within [{lo:g}, {hi:g}] (the PD node\'s range), got {value:g}')


def check_controller_args(args, gains: bool = True, tau_zero: bool = False) -> None:
    """check_gains and a finite tau > 0; tau = 0 (the ideal PD) where the loop is only analysed
    (`tau_zero`), never where the discrete PD runs."""
    if gains:
        check_gains(args)
    check_finite('--tau', args.tau)
    if tau_zero and args.tau < 0:
        raise FlexcartError(f'--tau must be >= 0 s, got {args.tau}')
    if not tau_zero and args.tau <= 0:
        raise FlexcartError(f'--tau must be > 0 s, got {args.tau}')
    if 0 < args.tau < MIN_TAU:
        # The filter pole -1/tau swamps the loop's: stability is judged to 1e-9 of the largest pole,
        # and the step grid follows it (1e-10 s gave "stable: no" for a stable loop).
        raise FlexcartError(f'--tau must be 0 (no filter) or >= {MIN_TAU:g} s (the PD node\'s least), got {args.tau}')


def add_reference_args(parser, setpoint_default: float) -> None:
    """The step of a run and what the derivative acts on."""
    parser.add_argument('--setpoint', type=float, default=setpoint_default,
                        help=f'step of the passive cart from its start position (m, default {setpoint_default})')
    parser.add_argument('--derivative-on', choices=['error', 'measurement'], default='error',
                        help="what the derivative acts on: 'error' (default) or 'measurement' (no setpoint kick)")


def check_reference_args(args, step: bool = True) -> None:
    """A finite setpoint; non-zero where it is the step that is analysed (`step`); a run of the
    node graph may hold the carts where they are."""
    check_finite('--setpoint', args.setpoint)
    if step and args.setpoint == 0:
        raise FlexcartError('--setpoint must be non-zero (it is the step size)')


# ------------------------------------------------------------------------------ the plant

def add_params_args(parser, carts: bool = True) -> None:
    parser.add_argument('--params', metavar='FILE', help='rig parameters YAML (default: the shipped rig.yaml)')
    if carts:
        parser.add_argument('--carts', type=int, metavar='N',
                            help='number of carts in the chain (default: as in the parameters file; the rig has 2)')


def add_plant_args(parser, carts: bool = True) -> None:
    """--params, --carts, --plant and --json of the analysis commands."""
    add_params_args(parser, carts)
    parser.add_argument('--plant', choices=['derived', 'seed'], default='derived',
                        help="'derived': G1 built from the parameters (default); 'seed': the seed's printed G1")
    add_json_arg(parser)


def add_json_arg(parser) -> None:
    parser.add_argument('--json', action='store_true', help='print one JSON object on stdout')


def check_carts(args, most: int = MAX_CARTS) -> None:
    carts = getattr(args, 'carts', None)
    if carts is not None and not 1 <= carts <= most:
        raise FlexcartError(f'--carts must be between 1 and {most}, got {carts}'
                            + (' (a transfer function of a longer chain loses its poles to round-off)'
                               if most == MAX_TF_CARTS else ''))


def params_from_args(args):
    """RigParams of --params and --carts."""
    from flexcart_core.params import ParamsError, load_params
    check_carts(args)
    try:
        return load_params(getattr(args, 'params', None), n_carts=getattr(args, 'carts', None))
    except ParamsError as exc:
        raise FlexcartError(str(exc)) from None


def check_seed_plant(plant: str, params) -> None:
    if plant == 'seed' and params.n_carts != 2:
        raise FlexcartError("--plant seed is the seed's 2-cart G1; it cannot be combined with --carts other than 2")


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
    check_carts(args, MAX_TF_CARTS)
    from flexcart_core import model
    params = params_from_args(args)
    if getattr(args, 'plant', 'derived') == 'seed':
        check_seed_plant('seed', params)
        return Plant(np.array(model.SEED_G1_NUM, float), np.array(model.SEED_G1_DEN, float), params, 'seed')
    num, den = model.g1_coefficients(params)
    return Plant(num, den, params, 'derived')


# ------------------------------------------------------------------------------ rates of the node graph

def add_rate_args(parser) -> None:
    parser.add_argument('--plant-rate', type=float, default=1000.0, help='plant sample rate (Hz, default 1000)')
    parser.add_argument('--controller-rate', type=float, default=500.0, help='controller rate (Hz, default 500)')


def check_rates(args) -> None:
    """--plant-rate and --controller-rate: positive, the plant rate a whole multiple (lockstep D)."""
    for name in ('plant_rate', 'controller_rate'):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise FlexcartError(f'--{name.replace("_", "-")} must be > 0 Hz, got {v}')
    if controller_divisor(args.plant_rate, args.controller_rate) is None:
        raise FlexcartError(f'--plant-rate must be a whole multiple of --controller-rate, got '
                            f'{args.plant_rate:g} and {args.controller_rate:g} Hz')


def check_run_length(args) -> None:
    """--duration of at least one controller period (checked rates first): a shorter run has no
    tick, and its step response no two samples."""
    if args.duration * args.controller_rate < 1:
        raise FlexcartError(f'--duration must be at least one controller period ({1 / args.controller_rate:g} s), '
                            f'got {args.duration}')


# ------------------------------------------------------------------------------ the gain grid

def add_grid_args(parser, kp=DEFAULT_KP, kd=DEFAULT_KD) -> None:
    parser.add_argument('--kp', nargs=3, metavar=('MIN', 'MAX', 'N'), default=None,
                        help=f'Kp grid, V/m (default {kp[0]:g} {kp[1]:g} {kp[2]})')
    parser.add_argument('--kd', nargs=3, metavar=('MIN', 'MAX', 'N'), default=None,
                        help=f'Kd grid, V*s/m (default {kd[0]:g} {kd[1]:g} {kd[2]})')


def grid_from_args(value, default, name: str) -> np.ndarray:
    if value is None:
        lo, hi, n = default
    else:
        try:
            lo, hi, n = float(value[0]), float(value[1]), value[2]
            if float(n) != int(float(n)):
                raise ValueError
            n = int(float(n))
        except (ValueError, OverflowError):    # OverflowError: N = inf
            raise FlexcartError(f'{name} expects MIN MAX N (numbers, N an integer), got {" ".join(value)}') from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise FlexcartError(f'{name}: MIN and MAX must be finite numbers')
    if n < 1:
        raise FlexcartError(f'{name}: N must be >= 1, got {n}')
    if n > MAX_GRID_POINTS:            # before the grid is built: N = 1e30 is no memory to allocate
        raise FlexcartError(f'{name}: a grid of {n} points is larger than {MAX_GRID_POINTS}')
    if n > 1 and not hi > lo:
        raise FlexcartError(f'{name}: MAX must be greater than MIN, got {lo:g} {hi:g}')
    return grid((lo, hi, n))


def check_grid_size(n_kp: int, n_kd: int) -> None:
    if n_kp * n_kd > MAX_GRID_POINTS:
        raise FlexcartError(f'grid of {n_kp * n_kd} points is larger than {MAX_GRID_POINTS}')


def check_seed(seed) -> None:
    if seed is not None and not 0 <= seed <= MAX_SEED:
        raise FlexcartError(f'--seed must be between 0 and {MAX_SEED}, got {seed}')


# ------------------------------------------------------------------------------ the Monte Carlo

def add_monte_carlo_args(parser, samples: int) -> None:
    parser.add_argument('--samples', type=int, default=samples, help=f'Monte Carlo samples (default {samples})')
    parser.add_argument('--seed', type=int, default=0, help='random seed (default 0)')
    parser.add_argument('--uncertainty', action='append', metavar='KEY=FRACTION', default=[],
                        help='relative half-width of the uniform uncertainty of a parameter (repeatable); defaults: '
                             'masses=0.1 spring_stiffness=0.1 spring_damping=0.2 armature_resistance=0.1; '
                             'KEY=0 holds a parameter at its nominal value')


def monte_carlo_setup(args):
    """(plant, uncertainty) from the plant args and the Monte Carlo args."""
    if getattr(args, 'plant', 'derived') == 'seed':
        raise FlexcartError("--plant seed is the seed's fixed numeric G1: the Monte Carlo perturbs the physical "
                            "parameters, use --plant derived")
    if args.samples < 1 or args.samples > 1_000_000:
        raise FlexcartError(f'--samples must be between 1 and 1000000, got {args.samples}')
    check_seed(args.seed)
    plant = plant_from_args(args)
    from flexcart_core.robust import parse_uncertainty
    return plant, parse_uncertainty(args.uncertainty, plant.params)


# ------------------------------------------------------------------------------ ROS domains

def check_domain_id(domain_id) -> None:
    if domain_id is not None and not 0 <= domain_id <= 232:
        raise FlexcartError(f'--domain-id must be in 0..232, got {domain_id}')


# ------------------------------------------------------------------------------ the live scope page

def check_scope_args(port: int, address: str, window: float, port_flag: str = '--port') -> None:
    """The page's port (free), address and window: of `flexcart scope` and `flexcart run --live`
    (`port_flag`: the option that gives the port)."""
    from ..scope.server import WINDOW_RANGE, listen_problem
    if not 1 <= port <= 65535:
        raise FlexcartError(f'{port_flag} must be in 1..65535, got {port}')
    if ':' in address:
        # Bokeh's allowed origins and the printed URL are host:port, which an IPv6 address breaks.
        raise FlexcartError(f'--address {address}: an IPv6 address is not served; give an IPv4 one (default 127.0.0.1)')
    lo, hi = WINDOW_RANGE
    if not lo <= window <= hi:
        raise FlexcartError(f'--window must be within [{lo:g}, {hi:g}] s, got {window:g}')
    problem = listen_problem(address, port)
    if problem == 'in use':
        raise FlexcartError(f'port {port} on {address} is in use (choose another with {port_flag})')
    if problem:
        raise FlexcartError(f'--address: {problem}')


NAMESPACE = re.compile(r'(/[A-Za-z_][A-Za-z0-9_]*)+')


def check_namespace(namespace: str) -> str:
    """A ROS namespace ('' or '/a/b'; a leading '/' is added): names of letters, digits and '_',
    not starting with a digit, joined by single '/'."""
    if not namespace:
        return ''
    ns = namespace if namespace.startswith('/') else '/' + namespace
    if not NAMESPACE.fullmatch(ns):
        raise FlexcartError(f'--namespace {namespace[:60]!r} is not a ROS namespace (names of letters, digits and _, '
                            'not starting with a digit, joined by single /)')
    return ns


# ------------------------------------------------------------------------------ output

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


def write_json(path, obj) -> None:
    path.write_text(json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + '\n')


def make_out_dir(path, flag: str = '--out'):
    """The output folder, created (parents too), and able to take a file: checked before the
    work, not found out at the first write after it (/sys/kernel exists and takes none)."""
    import os
    import tempfile
    from pathlib import Path
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out, prefix='.flexcart-write-check-')
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise FlexcartError(f'cannot write to {flag} {out}: {exc.strerror}') from None
    return out


# ------------------------------------------------------------------------------ distributed runs

def add_backend_args(parser) -> None:
    g = parser.add_argument_group('distributed run (Dask)')
    g.add_argument('--workers', type=int, metavar='N', default=None,
                   help='run the tasks on a local cluster of N worker processes (bound to 127.0.0.1); '
                        'default: serial in this process')
    g.add_argument('--scheduler', metavar='ADDRESS', default=None,
                   help='run on an existing Dask cluster, e.g. tcp://10.0.0.5:8786 (its workers need the flexcart env)')
    g.add_argument('--no-progress', action='store_true', help='no progress bar on stderr (also quiet under --json)')


SCHEDULER_ADDRESS = re.compile(r'(?:tcp://)?(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9][A-Za-z0-9.-]*):(\d{1,5})')


def check_scheduler_address(address: str) -> str:
    """tcp://HOST:PORT or HOST:PORT, refused in one line otherwise. distributed's Client raised
    on a malformed one, and its half-built object's __del__ then waited 20 s to close and printed
    a traceback."""
    m = SCHEDULER_ADDRESS.fullmatch(address)
    if not m or not 1 <= int(m.group(2)) <= 65535:
        raise FlexcartError(f'--scheduler {address[:80]!r} is not a scheduler address: give tcp://HOST:PORT '
                            '(the `dask scheduler` prints it)')
    return address


def backend_from_args(args):
    """SerialBackend, or a DaskBackend from --workers N / --scheduler ADDRESS."""
    workers = getattr(args, 'workers', None)
    scheduler = getattr(args, 'scheduler', None)
    if workers is not None and scheduler is not None:
        raise FlexcartError('--workers (a local cluster) and --scheduler (an existing one) exclude each other')
    if scheduler is not None:
        return cluster.DaskBackend.connect(check_scheduler_address(scheduler))
    if workers is None or workers == 0:
        return cluster.SerialBackend()
    if workers < 0 or workers > 512:
        raise FlexcartError(f'--workers must be between 0 (serial) and 512, got {workers}')
    try:
        return cluster.DaskBackend.local(workers)
    except Exception as exc:
        raise FlexcartError(f'--workers {workers}: cannot start a local Dask cluster: {exc}') from None


def progress_from_args(args, total: int, label: str) -> cluster.Progress:
    """The bar on stderr, quiet under --json / --no-progress. FLEXCART_PROGRESS_DELAY (s, default
    1) is how long a run must last before the bar shows."""
    import os
    try:
        delay = float(os.environ.get('FLEXCART_PROGRESS_DELAY', '1'))
    except ValueError:
        delay = 1.0
    return cluster.Progress(total, label, enabled=not (getattr(args, 'json', False) or getattr(args, 'no_progress', False)),
                            delay=delay)
