"""The plant node's parameters: declared read-only, checked, refused with a one-line reason.

The rig's physical parameters come from a rig YAML (flexcart_core's config/rig.yaml by default)
and each can be overridden as a node parameter of the same name; the rest say how the plant runs
(mode, rates, faults to inject, the lockstep handshake). Every value is checked before the rig
is built: a bad one raises NodeConfigError naming the parameter, and the node does not start.
"""
from __future__ import annotations

import math

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.parameter import Parameter

from flexcart_core.params import ParamsError, RigParams, default_params_path, load_params, with_n_carts
from flexcart_core.pd import controller_divisor
from flexcart_runtime.node_params import (NodeConfigError, declare_checked, declare_realtime_parameters,
                                          refuse_unknown_parameters)

MODES = ('lockstep', 'realtime')

# RigParams field -> description (units). Ranges are checked by params_from_dict (> 0 / >= 0).
RIG_FIELD_DOCS = {
    'masses': 'cart masses, index 0 active cart (kg)',
    'cart_friction': 'viscous friction of each cart (N*s/m)',
    'spring_stiffness': 'stiffness of each coupling spring (N/m)',
    'spring_damping': 'viscous damping of each coupling (N*s/m)',
    'pinion_radius': 'motor pinion radius rg (m)',
    'gear_ratio': 'planetary gearbox ratio N (-)',
    'torque_constant': 'motor torque constant Kt (N*m/A)',
    'backemf_constant': 'back-EMF constant Kb (V*s/rad)',
    'armature_resistance': 'armature resistance Ra (ohm)',
    'armature_inductance': 'armature inductance La (H)',
    'motor_friction': 'motor shaft viscous friction Bm (N*m*s/rad)',
    'motor_inertia': 'rotor inertia Jm (kg*m^2)',
    'travel': 'cart travel between the end stops, centred on x = 0 (m)',
    'encoder_resolution': 'cart encoder resolution (m/count)',
    'encoder_bits': 'encoder counter width (bit, counts wrap signed)',
    'dac_bits': 'D/A resolution (bit)',
    'dac_range': 'D/A full scale +-dac_range (V)',
    'amplifier_gain': 'power amplifier gain (V/V)',
    'voltage_limit': 'amplifier supply limit +-voltage_limit at the motor (V)',
    'max_current': 'recommended maximum motor current (A)',
}


def _declare(node, name, default, description, **kwargs):
    return declare_checked(node, name, default, description, **kwargs)


def _declare_run_length(node) -> None:
    node.duration = _declare(node, 'duration', 0.0, 'simulated run length (s); 0 = run forever',
                             floats=(0.0, 1e7))
    if 0 < node.duration and round(node.duration * node.rate) == 0:
        # It rounded to 0 samples, which is "run forever".
        raise NodeConfigError(f'parameter duration: must be 0 (run forever) or at least one plant period '
                              f'({1 / node.rate:g} s), got {node.duration:g}')


def _declare_start_readers(node) -> None:
    """The readers the plant waits for before its first sample."""
    node.wait_subscribers = _declare(node,
        'wait_subscribers', 1,
        'start only when encoder has this many subscribers (controller [+ recorder]); '
        'plant_state then needs wait_subscribers - 1', ints=(0, 100))
    node.wait_clock_subscribers = _declare(node,
        'wait_clock_subscribers', -1,
        'lockstep: start only when /clock has this many subscribers; -1 = wait_subscribers - 1',
        ints=(-1, 100))
    if node.wait_clock_subscribers < 0:
        node.wait_clock_subscribers = node.wait_subscribers - 1


def declare_plant_parameters(node) -> None:
    """Declare and check every plant parameter; set them as attributes of `node` (rig_params, rate,
    mode, ...). Raises NodeConfigError (or ParamsError from the rig YAML) on a bad value."""
    params_file = _declare(node, 'params_file', str(default_params_path()),
                                'rig parameters YAML (default: the installed config/rig.yaml)')
    file_params = load_params(params_file)
    n_carts = _declare(node, 'n_carts', file_params.n_carts, 'number of carts in the chain',
                            ints=(1, 100))     # as flexcart run --carts, simulate and ladder
    base = with_n_carts(file_params, n_carts)
    values = {}
    for name, value in base.as_dict().items():
        default = [float(v) for v in value] if isinstance(value, list) else value
        values[name] = _declare(node, name, default, RIG_FIELD_DOCS[name])
    try:
        node.rig_params: RigParams = base.replace(**values)
    except ParamsError as exc:
        raise NodeConfigError(str(exc)) from None

    node.initial_position = _declare(node, 
        'initial_position', 0.0, 'initial position of every cart (m, from the travel centre)',
        floats=(-base.travel / 2, base.travel / 2))
    desc = ParameterDescriptor(description='per-cart initial positions (m); unset = initial_position '
                                           'for every cart', read_only=True)
    per_cart = node.declare_parameter('initial_positions', Parameter.Type.DOUBLE_ARRAY, desc).value
    node.initial_positions = [] if per_cart is None else [float(x) for x in per_cart]
    if not node.initial_positions:
        pass
    elif len(node.initial_positions) != n_carts:
        raise NodeConfigError(f'parameter initial_positions: needs {n_carts} values, '
                              f'got {len(node.initial_positions)}')
    elif any(not math.isfinite(x) or abs(x) > base.travel / 2 for x in node.initial_positions):
        raise NodeConfigError('parameter initial_positions: every value must be finite and within '
                              f'+-{base.travel / 2:g} m')
    node.encoder_noise = _declare(node, 'encoder_noise', 0.0, 'encoder noise std dev (counts)',
                                       floats=(0.0, 1e4))
    node.rng_seed = _declare(node, 'rng_seed', 0, 'seed of encoder noise and drops', ints=(0, 2**31 - 1))
    node.drop_probability = _declare(node, 
        'drop_probability', 0.0, 'probability that an encoder sample is not published (seeded)',
        floats=(0.0, 1.0))
    node.encoder_delay_samples = _declare(node, 
        'encoder_delay_samples', 0, 'encoder message of sample k carries the counts of sample k - d '
        '(delay in plant periods; 0 = none)', ints=(0, 10000))
    node.rate = _declare(node, 'rate', 1000.0, 'plant step rate (Hz)', floats=(1.0, 100000.0))
    node.mode = _declare(node, 'mode', 'lockstep', "'lockstep' (plant owns time) or 'realtime'",
                              choices=MODES)
    node.controller_rate = _declare(node, 'controller_rate', 500.0,
                                         'controller rate (Hz); lockstep decimation D = rate/controller_rate',
                                         floats=(0.001, 100000.0))
    ratio = node.rate / node.controller_rate
    divisor = controller_divisor(node.rate, node.controller_rate)
    if node.mode == 'lockstep' and divisor is None:
        raise NodeConfigError(f'parameter controller_rate: rate / controller_rate must be a positive '
                              f'integer, got {node.rate:g} / {node.controller_rate:g} = {ratio:g}')
    node.decimation = divisor or max(1, int(round(ratio)))
    node.command_timeout = _declare(node, 
        'command_timeout', 0.05, 'a command older than this drives the amplifier to 0 V (s)',
        floats=(1e-4, 3600.0))
    _declare_run_length(node)
    _declare_start_readers(node)
    node.republish_period = _declare(node, 
        'republish_period', 0.5, 'lockstep: re-publish an unanswered sample after this long (s wall)',
        floats=(1e-3, 60.0))
    node.lockstep_timeout = _declare(node, 
        'lockstep_timeout', 5.0, 'lockstep: wall time without an answer before the controller is '
        'taken as lost and the tick runs at 0 V (s)', floats=(1e-3, 3600.0))
    node.progress = _declare(node, 'progress', False, 'publish the run\'s progress on plant_progress (the launcher follows it)')
    node.owner_timeout = _declare(node, 
        'owner_timeout', 0.5, 'the source owning the motor is released after this long without '
        'a command from it; the next source heard then owns it (s)', floats=(1e-3, 3600.0))
    if node.owner_timeout < node.command_timeout:
        raise NodeConfigError(f'parameter owner_timeout: must be >= command_timeout '
                              f'({node.command_timeout:g} s), got {node.owner_timeout:g}')
    declare_realtime_parameters(node, node.mode)
    if node.get_parameter('use_sim_time').value:
        # In lockstep its watchdog timer would wait for the /clock only this plant publishes.
        raise NodeConfigError('parameter use_sim_time: must be false (the plant owns the time: in lockstep '
                              'it publishes /clock itself, in realtime the samples follow the wall clock)')
    refuse_unknown_parameters(node)
