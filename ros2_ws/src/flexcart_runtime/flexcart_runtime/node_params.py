"""Declaring node parameters with descriptors and checking them at start-up (both nodes).

The only ROS-dependent helper of flexcart_plant besides plant_node; the controller node uses it too.
"""
from __future__ import annotations

import difflib
import math

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter


class NodeConfigError(Exception):
    """A parameter is invalid at start-up; the message is one line naming it."""


def declare_checked(node, name, default, description, *, floats=None, ints=None, read_only=True,
                    choices=None):
    """Declare `name` with a descriptor (description, range, choices) and return its value.

    rclpy enforces the declared ranges on overrides; NaN/inf and values outside `choices` are
    refused here with NodeConfigError.
    """
    desc = ParameterDescriptor(description=description, read_only=read_only)
    if floats is not None:
        desc.floating_point_range = [FloatingPointRange(from_value=float(floats[0]), to_value=float(floats[1]),
                                                        step=0.0)]
    if ints is not None:
        desc.integer_range = [IntegerRange(from_value=int(ints[0]), to_value=int(ints[1]), step=1)]
    if choices is not None:
        desc.additional_constraints = 'one of: ' + ', '.join(choices)
    value = node.declare_parameter(name, default, desc).value
    if isinstance(value, float) and not math.isfinite(value):
        raise NodeConfigError(f'parameter {name}: must be finite, got {value!r}')
    if choices is not None and value not in choices:
        raise NodeConfigError(f'parameter {name}: must be one of {", ".join(choices)}, got {value!r}')
    return value


def refuse_unknown_parameters(node) -> None:
    """Refuse a start-up override of a name `node` did not declare (call after declaring all).

    rclpy keeps such an override and nothing reads it: `-p drop_probabilty:=0.1` would run the rig
    without drops, and say nothing. A parameters file's `/**` section reaches every node, so
    it may hold only names they all have (give each node its own section).
    """
    unknown = sorted(name for name in getattr(node, '_parameter_overrides', {}) if not node.has_parameter(name))
    if unknown:
        name = unknown[0]
        close = difflib.get_close_matches(name, list(node.get_parameters_by_prefix('')), n=1)
        raise NodeConfigError(f'parameter {name}: no such parameter'
                              + (f' (did you mean {close[0]}?)' if close else '')
                              + (f'; also unknown: {", ".join(unknown[1:])}' if len(unknown) > 1 else ''))


def accept_integers_for_doubles(node, names) -> None:
    """Integer values for the DOUBLE parameters `names` are taken as doubles (40 -> 40.0).

    `ros2 param set /node kp 40` and `-p kp:=40` send an INTEGER, which rclpy refuses for a
    DOUBLE parameter ("Wrong parameter type"). Call before declaring: start-up overrides are
    converted here, run-time sets by a pre-set callback (before rclpy checks the type).
    """
    from rclpy.parameter import Parameter
    names = set(names)
    overrides = getattr(node, '_parameter_overrides', {})
    for name in names:
        p = overrides.get(name)
        if p is not None and p.type_ == Parameter.Type.INTEGER:
            overrides[name] = Parameter(name, Parameter.Type.DOUBLE, float(p.value))

    def convert(params):
        return [Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
                if p.name in names and p.type_ == Parameter.Type.INTEGER else p for p in params]
    node.add_pre_set_parameters_callback(convert)


DEFAULT_THREAD_PRIORITY = 50     # ros2_control's default thread_priority
MAX_CPUS = 8192                  # Linux's largest NR_CPUS: a CPU number beyond is a typo


def declare_realtime_parameters(node, mode: str) -> None:
    """thread_priority, lock_memory, cpu_latency_us and cpu_affinity (both nodes): how the process is
    scheduled. Sets node.realtime_scheduling = (priority, lock_memory, cpu_latency_us, cpu_affinity):
    all four in realtime; in lockstep the CPU wake-up latency request and the affinity (priority 0,
    memory not locked): its samples wait for each other and need no deadline, and at a real-time
    priority its flat-out loop would starve the recorder, but every hand-off wakes the other node,
    and a halted idle CPU wakes slowly (the request made the recorded lockstep run ~1.2x faster,
    bench/bench_graph.py).
    node_main.run_node applies it: only a node that is its own process (an executable), never a
    node created inside another program (a test, the pytest rig)."""
    priority = declare_checked(
        node, 'thread_priority', DEFAULT_THREAD_PRIORITY, 'realtime: SCHED_FIFO priority of the '
        "node's threads (1-98; 0 = normal scheduling); not permitted -> a warning, normal scheduling",
        ints=(0, 98))
    lock = declare_checked(node, 'lock_memory', True, 'realtime: lock the process memory (mlockall); '
                           'not permitted -> a warning, unlocked')
    latency = declare_checked(
        node, 'cpu_latency_us', 0, 'realtime and lockstep: hold a PM QoS request (/dev/cpu_dma_latency) '
        'that CPUs wake within this many us while the node runs (machine-wide: idle CPUs poll); -1 = none',
        ints=(-1, 1_000_000))
    cpus = declare_checked(
        node, 'cpu_affinity', Parameter.Type.INTEGER_ARRAY, 'realtime and lockstep: the CPUs every thread of '
        'the process runs on (e.g. [1]); unset or [] = every CPU; a CPU the process may not use -> a warning, '
        'not pinned')
    cpus = tuple(cpus or ())
    if any(not 0 <= c < MAX_CPUS for c in cpus):
        raise NodeConfigError(f'parameter cpu_affinity: CPU numbers are 0..{MAX_CPUS - 1}, got {list(cpus)}')
    node.realtime_scheduling = ((priority, lock, latency, cpus) if mode == 'realtime'
                                else (0, False, latency, cpus))
