"""What the launcher starts each node with: `--ros-args -p name:=value ...` for the plant and the
controller, the command line of the recorder (with the run's description for the bag)."""
from __future__ import annotations

import math
import sys
from pathlib import Path

from flexcart_core.errors import FlexcartError


def format_param(name: str, value) -> str:
    """`name:=value` for --ros-args -p, keeping floats floats (1.0, not 1) and lists as YAML."""
    if isinstance(value, bool):
        text = 'true' if value else 'false'
    elif isinstance(value, float):
        text = repr(float(value)) if math.isfinite(value) else ('.nan' if math.isnan(value) else
                                                              ('.inf' if value > 0 else '-.inf'))
    elif isinstance(value, (list, tuple)):
        text = '[' + ', '.join(format_param('x', v).split(':=', 1)[1] for v in value) + ']'
    else:
        text = str(value)
    return f'{name}:={text}'


def parse_node_arg(item: str, node: str = 'plant') -> tuple[str, str]:
    name, sep, value = item.partition(':=')
    if not sep or not name:
        raise FlexcartError(f'--{node}-arg expects name:=value, got {item!r}')
    return name, value


# The node parameters a run sets from its own arguments (-> the option of `flexcart run` that does;
# None: from the readers of the run). A --plant-arg or --controller-arg of one would reach one node
# and leave the other, the launcher's bookkeeping and the bag's description at the old value: a
# plant at 2 kHz under a controller dividing 1 kHz, a 0.5 s plant in a run the launcher ends at
# 0.2 s, a realtime controller answering a lockstep plant. The controller's voltage_limit,
# encoder_resolution and travel (from the rig parameters) stay open: a controller set up unlike its rig.
RUN_OWNED = {
    'plant': {'mode': '--mode', 'rate': '--plant-rate', 'controller_rate': '--controller-rate',
              'duration': '--duration', 'n_carts': '--carts', 'params_file': '--params',
              'wait_subscribers': None, 'wait_clock_subscribers': None, 'progress': None},
    'controller': {'mode': '--mode', 'kp': '--kp', 'kd': '--kd', 'tau': '--tau', 'pd_form': '--pd-form',
                   'derivative_on': '--derivative-on', 'setpoint': '--setpoint', 'rate': '--controller-rate',
                   'plant_rate': '--plant-rate', 'n_carts': '--carts', 'wait_subscribers': None}}


def check_extra_items(node: str, items: list[str], pinned: bool) -> None:
    """Refuse an extra parameter of `node` ('plant' or 'controller') that the run sets itself."""
    for item in items:
        name = item.partition(':=')[0]
        if name in RUN_OWNED[node]:
            option = RUN_OWNED[node][name]
            raise FlexcartError(f'--{node}-arg {name}: the run sets it itself'
                                + (f'; use {option}' if option else ', from the readers it starts'))
        if pinned and name == 'cpu_affinity':
            raise FlexcartError(f'--{node}-arg cpu_affinity: --pin-cpus sets it; give one of the two')


def param_items(items, node: str = 'plant') -> list[str]:
    """Extra parameters of `node`, a dict or 'name:=value' strings, as 'name:=value' strings."""
    if isinstance(items, dict):
        return [format_param(k, v) for k, v in items.items()]
    return ['{}:={}'.format(*parse_node_arg(item, node)) for item in items]


def ros_args(values: dict, more: list[str], namespace: str = '') -> list[str]:
    out = ['--ros-args']
    for k, v in values.items():
        out += ['-p', format_param(k, v)]
    for item in more:
        out += ['-p', item]
    if namespace:
        out += ['-r', f'__ns:={namespace}']
    return out


def plant_parameters(params, mode: str, duration: float, plant_rate: float, controller_rate: float,
                     readers: int, clock_readers: int, params_file) -> dict:
    """readers: subscribers of `encoder` the plant waits for before its first sample (of
    plant_state one fewer: the controller reads only the encoder); clock_readers: of /clock (the
    recorder's; the PD node reads no clock, nor does the live scope)."""
    out = dict(mode=mode, rate=float(plant_rate), controller_rate=float(controller_rate),
               duration=float(duration), wait_subscribers=readers, wait_clock_subscribers=clock_readers,
               progress=True, n_carts=params.n_carts)
    if params_file is not None:
        out['params_file'] = str(Path(params_file).resolve())
    return out


def controller_parameters(params, mode: str, kp: float, kd: float, tau: float, pd_form: str,
                          derivative_on: str, setpoint: float, plant_rate: float, controller_rate: float,
                          readers: int) -> dict:
    """readers: subscribers of motor_command the controller holds its lockstep commands for.

    No use_sim_time, in lockstep either: the PD node reads no clock (its ticks are the samples it
    answers, its commands carry their stamps). Its /clock reader (rclpy's TimeSource) cost a
    composed run ~14 % of its speed, every /clock turned into Python objects and a callback, and a
    separate run ~6 %, one datagram of ten per tick."""
    return dict(mode=mode, kp=float(kp), kd=float(kd), tau=float(tau), pd_form=pd_form,
                derivative_on=derivative_on, setpoint=float(setpoint), rate=float(controller_rate),
                plant_rate=float(plant_rate), voltage_limit=float(params.voltage_limit),
                encoder_resolution=float(params.encoder_resolution), travel=float(params.travel),
                n_carts=params.n_carts, wait_subscribers=readers)


def recorder_argv(bag_path: Path, storage: str, meta: dict, namespace: str = '') -> list[str]:
    """`python -m flexcart_recorder.recorder ...` (the module the installed `recorder` executable
    runs), with the run's description as --meta (the bag's custom_data). -X faulthandler: a crash
    of the recorder leaves its Python stack in recorder.log."""
    argv = [sys.executable, '-X', 'faulthandler', '-m', 'flexcart_recorder.recorder', '--bag', str(bag_path),
            '--storage', storage]
    for k, v in meta.items():
        argv += ['--meta', f'{k}={v!r}' if isinstance(v, float) else f'{k}={v}']
    if namespace:
        argv += ['--namespace', namespace]
    return argv


def pinned_placement(allowed) -> dict | None:
    """`flexcart run --pin-cpus`: node -> the CPUs its threads run on, from the CPUs the launcher
    may use (`allowed`, os.sched_getaffinity): the plant alone on the first, the controller on the
    second, the recorder on every one but the plant's. None with fewer than two. Why this one, of
    the placements of three processes on two CPUs (alternated recorded 10 s lockstep runs, this
    2-core VM, quiet): controller and recorder together 1.09x faster than plant and recorder
    together (5 of 6 pairs), 1.22x faster than no pinning (9 of 10)."""
    cpus = sorted(allowed)
    if len(cpus) < 2:
        return None
    return {'plant': (cpus[0],), 'controller': (cpus[1],), 'recorder': tuple(cpus[1:])}


def pin_arguments(argvs: dict, placement: dict) -> dict:
    """`argvs` with each node's CPUs added: the nodes' cpu_affinity parameter (the end of their
    --ros-args), the recorder's --cpu-affinity."""
    from flexcart_runtime.realtime import cpu_list
    out = dict(argvs)
    for name in ('plant', 'controller'):
        if name in out:
            out[name] = out[name] + ['-p', f'cpu_affinity:=[{", ".join(map(str, placement[name]))}]']
    if 'recorder' in out:
        out['recorder'] = out['recorder'] + ['--cpu-affinity', cpu_list(placement['recorder'])]
    return out
