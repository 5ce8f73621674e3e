"""Start the rig graph as separate processes, wait for the run, stop it cleanly.

`run_graph(...)` is the one entry point (the `flexcart run` command, the demo and the ladder
call it). Processes: the recorder (if a bag is asked for), the PD controller and the plant,
each the installed executable with `--ros-args -p name:=value ...`, in the environment of
`rosenv.child_environment()` on an isolated ROS domain unless one is given.

Order: recorder, controller and plant start at once (imports and discovery overlap). The plant
waits until its topics have the expected subscribers (`wait_subscribers`), the controller until
`motor_command` has them, so no sample is published before every reader is matched; with a
recorder the plant also waits at its start gate until the recorder has matched the controller's
motor_command (node_main.wait_start_gate).
The plant ends the run itself after `duration` (lockstep and realtime); at its last sample the
controller gets SIGINT, and the recorder once the plant and the controller are gone (each then
SIGTERM, then SIGKILL if it does not go). Writers before their reader: the plant and the
controller wait at their end until their readers acknowledged what they sent, and a recorder
that is behind (a loaded machine) gets what it still lacks only from writers that still exist.
"""
from __future__ import annotations

import math
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import rosenv
from .rosenv import fastdds_profiles_file
START_GATE = 'FLEXCART_START_GATE'    # = flexcart_plant.node_main.START_GATE
from .errors import FlexcartError

PLANT_EXE = rosenv.WS_INSTALL / 'flexcart_plant' / 'lib' / 'flexcart_plant' / 'plant_node'
CONTROLLER_EXE = rosenv.WS_INSTALL / 'flexcart_controller' / 'lib' / 'flexcart_controller' / 'pd_controller'
# Domain ids the launcher picks from: within the range Fast DDS maps to ports below the Linux
# ephemeral range (domain <= 101), away from 0 (the default everybody else uses).
DOMAIN_RANGE = (20, 101)
STOP_TIMEOUTS = (5.0, 3.0)     # s after SIGINT, then after SIGTERM, before SIGKILL
READY_TIMEOUT = 30.0           # s for the recorder to subscribe
# Safe stop after a node died mid-run: the plant and the recorder run on for the plant's
# command_timeout (its amplifier goes to 0 V) plus REST_TIME for the carts to come to rest
# (from 0.6 m/s, the fastest at 5 V, they are below 1 mm/s 0.62 s after 0 V: the Rig at 0 V,
# back-EMF braking), before the rest is stopped. In lockstep the plant first waits its
# lockstep_timeout (wall) for the lost controller; sim time stands still meanwhile.
REST_TIME = 1.0                # s
FAULT_FILE = 'flexcart_fault.yaml'   # written into the bag directory after a node died


@dataclass
class RunResult:
    """What a graph run left behind. returncodes: node name -> exit status."""
    bag_path: Path | None
    returncodes: dict[str, int]
    domain_id: int
    mode: str
    duration: float            # simulated s asked for
    sim_time: float            # simulated s reached (last progress line of the plant)
    wall_time: float           # s from the plant's start to its exit
    log_dir: Path
    failed: str | None = None  # name of the node that failed, if any
    message: str = ''
    cpu_seconds: dict = field(default_factory=dict)   # node -> user + system CPU s (sampled)
    sim_wall_time: float = 0.0  # s from the plant's first sample to its last (no start-up/shutdown)
    startup_time: float = 0.0   # s from run_graph's call to the plant's first sample (loop closed)
    startup_events: dict = field(default_factory=dict)  # 'node: event' -> s after run_graph's call
    shutdown_events: dict = field(default_factory=dict)  # 'node gone' -> s after the last sample
    shutdown_time: float = 0.0  # s from the plant's last sample to every process gone

    @property
    def ok(self) -> bool:
        return self.failed is None




PROBED_PARTICIPANTS = 8        # participant indices whose ports pick_domain_id checks


def domain_in_use(domain_id: int) -> bool:
    """True when a DDS participant on this machine holds one of the first unicast ports of the
    domain (RTPS port mapping: 7400 + 250 d + 10 + 2 i metatraffic, + 11 + 2 i user data, for
    participant index i; each participant takes the lowest free index)."""
    base = 7400 + 250 * domain_id
    for i in range(PROBED_PARTICIPANTS):
        for port in (base + 10 + 2 * i, base + 11 + 2 * i):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                try:
                    sock.bind(('0.0.0.0', port))
                except OSError:
                    return True
    return False


def pick_domain_id() -> int:
    """A free ROS_DOMAIN_ID: random in DOMAIN_RANGE, skipping domains whose ports a participant
    holds. Several people run graphs on one machine: a bench run that shared its domain with
    another rig had its controller answer the other plant's samples ("sample 0 again: a new
    plant run") and its own plant take the controller as lost, a 10 s run taking minutes.
    (Two launchers picking the same free domain in the same moment can still collide.)"""
    rng = random.Random(os.getpid() ^ time.time_ns())
    candidates = list(range(DOMAIN_RANGE[0], DOMAIN_RANGE[1] + 1))
    rng.shuffle(candidates)
    for domain_id in candidates:
        if not domain_in_use(domain_id):
            return domain_id
    return candidates[0]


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


def parse_plant_arg(item: str) -> tuple[str, str]:
    name, sep, value = item.partition(':=')
    if not sep or not name:
        raise FlexcartError(f'--plant-arg expects name:=value, got {item!r}')
    return name, value


# Lines whose first appearance the start-up breakdown times (RunResult.startup_events).
STARTUP_MARKERS = ('plant up', 'PD up', 'recorder: ready', 'recorder: matched')
NODE_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def popen_holding_stop_signals(argv: list[str], **kwargs) -> subprocess.Popen:
    """subprocess.Popen with SIGINT/SIGTERM blocked in the child (a signal mask survives exec).

    The node executables unblock them as soon as their own handlers are in
    (flexcart_plant.node_entry), so a stop sent while a node is still starting (the interpreter,
    its imports) waits for that moment and then ends it cleanly, instead of interrupting an
    import with a traceback. Only for the node executables: a child that never unblocks would
    ignore every stop until SIGKILL."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, NODE_STOP_SIGNALS)
    try:
        return subprocess.Popen(argv, **kwargs)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class _Proc:
    """A child process with its output logged to a file and scanned for progress."""

    def __init__(self, name: str, argv: list[str], env: dict, log_dir: Path, node: bool = False,
                 pass_fds: tuple = ()):
        self.name = name
        self.started = time.monotonic()
        self.seen: dict[str, float] = {}   # start-up marker -> time.monotonic() it was first seen
        self.log_path = log_dir / f'{name}.log'
        self.log = open(self.log_path, 'w')
        self.progress = 0.0
        self.first_progress = None    # wall time of the plant's first / last progress line
        self.last_progress = None
        self.ready = threading.Event()
        self.matched: set[str] = set()   # recorder: topics it reported matched
        start = popen_holding_stop_signals if node else subprocess.Popen
        self.popen = start(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True, bufsize=1, start_new_session=True, pass_fds=pass_fds)
        self.thread = threading.Thread(target=self._pump, daemon=True)
        self.thread.start()
        self.cpu = 0.0
        self.interrupted = False
        try:
            import psutil
            self._ps = psutil.Process(self.popen.pid)
        except Exception:  # psutil missing or the process gone: no CPU figures
            self._ps = None

    def sample_cpu(self) -> None:
        """Remember the child's CPU time (s); the last sample before it exits is what is reported."""
        if self._ps is None:
            return
        try:
            t = self._ps.cpu_times()
            self.cpu = t.user + t.system
        except Exception:  # exited between the poll and now
            self._ps = None

    def _pump(self) -> None:
        for line in self.popen.stdout:
            if line.startswith('progress '):
                try:
                    self.progress = float(line.split()[1])
                except (IndexError, ValueError):
                    continue
                now = time.monotonic()
                if self.first_progress is None:
                    self.first_progress = now
                self.last_progress = now
                continue
            for marker in STARTUP_MARKERS:
                if marker in line and marker not in self.seen:
                    self.seen[marker] = time.monotonic()
            if line.startswith('recorder: ready'):
                self.ready.set()
            elif line.startswith('recorder: matched '):
                self.matched.add(line.split(maxsplit=2)[2].strip())
            self.log.write(line)
            self.log.flush()

    def poll(self):
        return self.popen.poll()

    def interrupt(self) -> None:
        """SIGINT now (stop() then only waits for it before SIGTERM)."""
        if self.popen.poll() is None and not self.interrupted:
            self.interrupted = True
            self.popen.send_signal(signal.SIGINT)

    def stop(self) -> int:
        """SIGINT, then SIGTERM, then SIGKILL; the exit status (negative: killed by a signal)."""
        for sig, timeout in ((signal.SIGINT, STOP_TIMEOUTS[0]), (signal.SIGTERM, STOP_TIMEOUTS[1]),
                             (signal.SIGKILL, 5.0)):
            if self.popen.poll() is not None:
                break
            try:
                if not (sig == signal.SIGINT and self.interrupted):   # one SIGINT only
                    self.popen.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                continue
        code = self.popen.wait()
        self.thread.join(timeout=2.0)
        self.log.close()
        return code

    def last_line(self) -> str:
        """The last error line of the log ('' when there is none: never an unrelated INFO line)."""
        if self.popen.poll() is not None and self.thread.is_alive():
            # Exited: let the pump write what the process printed last (it ends at the pipe's
            # end). Read at once, the log could lack its last lines: issue 17's report "recorder
            # failed: recorder: matched /clock" of a recorder whose log went on to "closed".
            self.thread.join(timeout=2.0)
        try:
            lines = [ln.strip() for ln in self.log_path.read_text().splitlines() if ln.strip()]
        except OSError:
            return ''
        errors = [ln for ln in lines if ('error' in ln.lower() or 'Traceback' in ln or ln.startswith('[FATAL]'))
                  and not ln.startswith(('[INFO]', '[DEBUG]'))]
        return errors[-1] if errors else ''

    def how_it_ended(self, code: int | None = None) -> str:
        """'killed by SIGKILL', 'exited with status 2: <its error line>'."""
        code = self.popen.poll() if code is None else code
        return describe_exit(code, self.last_line())


def describe_exit(code, error_line: str = '') -> str:
    """How a process ended, from its exit status (negative: the signal that killed it)."""
    if code is None:
        return 'still running'
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f'signal {-code}'
        text = f'killed by {name}'
    elif code >= 128 and code - 128 in {s.value for s in signal.Signals}:
        text = f'exited with status {code} (killed by {signal.Signals(code - 128).name} under a wrapper?)'
    else:
        text = f'exited with status {code}'
    return text + (f': {error_line}' if error_line else '')


def _param_float(items, name: str, default: float) -> float:
    """The float value of `name` among 'name:=value' strings, else default."""
    for item in items:
        key, _, value = item.partition(':=')
        if key == name:
            try:
                return float(value)
            except ValueError:
                return default
    return default


def safe_stop_window(mode: str, plant_items) -> float:
    """s wall the plant and the recorder run on after a node died (see REST_TIME)."""
    window = _param_float(plant_items, 'command_timeout', 0.05) + REST_TIME
    if mode == 'lockstep':
        window += _param_float(plant_items, 'lockstep_timeout', 5.0)
    return window


def write_fault(bag_path, fault: dict) -> None:
    """The fault record beside the bag's metadata (read by `flexcart analyze`)."""
    import yaml
    try:
        (Path(bag_path) / FAULT_FILE).write_text(yaml.safe_dump(fault, sort_keys=False))
    except OSError:
        pass   # no bag directory (the recorder never started): the error message says it all


def run_graph(kp: float, kd: float, setpoint: float, duration: float, *, mode: str = 'lockstep',
              bag: str | os.PathLike | None = None, domain_id: int | None = None,
              params_file: str | os.PathLike | None = None, n_carts: int | None = None,
              tau: float = 0.005, pd_form: str = 'filtered-derivative', derivative_on: str = 'error',
              plant_rate: float = 1000.0, controller_rate: float = 500.0,
              plant_args: dict | list | tuple = (), controller_args: dict | list | tuple = (),
              progress: bool | None = None, timeout: float | None = None,
              log_dir: str | os.PathLike | None = None, namespace: str = '',
              node_wrappers: dict | None = None, node_env: dict | None = None,
              shared_memory: bool = False, extra_readers: int = 0, storage: str = 'mcap') -> RunResult:
    """Run plant + PD controller (+ recorder) as separate processes for `duration` simulated s.

    kp (V/m), kd (V*s/m), setpoint (m, last cart, from its start position), duration (s > 0).
    plant_args / controller_args: extra node parameters, a dict or 'name:=value' strings.
    node_wrappers: node name ('plant', 'controller', 'recorder') -> argv prefix, e.g.
    ['ip', 'netns', 'exec', 'hostA'] to start that node on another (namespaced) host; node_env:
    node name -> extra environment variables (e.g. ROS_STATIC_PEERS) for that node only.
    shared_memory: let Fast DDS carry user data over shared memory (rosenv.fastdds_profiles:
    off by default, because a SIGKILLed node can then silence its peers for seconds).
    extra_readers: readers of `encoder` and `plant_state` besides the recorder and the controller
    (the live scope of `flexcart run --live`) that the plant waits for before its first sample.
    storage: the bag's rosbag2 storage, 'mcap' (default) or 'sqlite3'.
    Raises FlexcartError on bad arguments or when a node fails (naming it); returns RunResult.
    """
    t_call = time.monotonic()
    for name, value in (('kp', kp), ('kd', kd), ('setpoint', setpoint), ('duration', duration),
                        ('tau', tau)):
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise FlexcartError(f'{name} must be a finite number, got {value!r}')
    if not duration > 0:
        raise FlexcartError(f'duration must be > 0 s, got {duration}')
    if storage not in ('mcap', 'sqlite3'):
        raise FlexcartError(f"storage must be 'mcap' or 'sqlite3', got {storage!r}")
    if mode not in ('lockstep', 'realtime'):
        raise FlexcartError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
    if domain_id is None:
        domain_id = pick_domain_id()
    if not (isinstance(domain_id, int) and 0 <= domain_id <= 232):
        raise FlexcartError(f'domain id must be an integer in 0..232, got {domain_id!r}')
    for exe in (PLANT_EXE, CONTROLLER_EXE):
        if not os.access(exe, os.X_OK):
            raise FlexcartError(f'{exe} is not installed; run make setup')
    if params_file is not None and not Path(params_file).is_file():
        raise FlexcartError(f'parameters file {params_file} does not exist')
    bag_path = Path(bag).resolve() if bag is not None else None
    if bag_path is not None:
        if bag_path.exists():
            raise FlexcartError(f'bag {bag_path} exists already; choose a new directory')
        if not bag_path.parent.is_dir():
            raise FlexcartError(f'directory {bag_path.parent} for the bag does not exist')
    log_dir = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(prefix='flexcart-run-'))
    log_dir.mkdir(parents=True, exist_ok=True)
    if progress is None:
        progress = sys.stderr.isatty()

    def extra(items):
        if isinstance(items, dict):
            return [format_param(k, v) for k, v in items.items()]
        return [f'{n}:={v}' for n, v in map(parse_plant_arg, items)]

    from flexcart_plant.params import load_params
    params = load_params(params_file, n_carts=n_carts)
    recording = bag_path is not None
    waiters = 2 if recording else 1
    common = {'mode': mode}
    plant_params = dict(common, rate=float(plant_rate), controller_rate=float(controller_rate),
                        duration=float(duration), wait_subscribers=waiters + int(extra_readers), progress=True,
                        n_carts=params.n_carts)
    if params_file is not None:
        plant_params['params_file'] = str(Path(params_file).resolve())
    ctl_params = dict(common, kp=float(kp), kd=float(kd), tau=float(tau), pd_form=pd_form,
                      derivative_on=derivative_on, setpoint=float(setpoint), rate=float(controller_rate),
                      plant_rate=float(plant_rate), voltage_limit=float(params.voltage_limit),
                      encoder_resolution=float(params.encoder_resolution), n_carts=params.n_carts,
                      wait_subscribers=waiters, use_sim_time=(mode == 'lockstep'))

    def ros_args(values: dict, more: list[str]) -> list[str]:
        out = ['--ros-args']
        for k, v in values.items():
            out += ['-p', format_param(k, v)]
        for item in more:
            out += ['-p', item]
        if namespace:
            out += ['-r', f'__ns:={namespace}']
        return out

    # Synchronous publication: Fast DDS writes in the publishing thread instead of handing every
    # message to its asynchronous thread (less CPU per message at kHz rates, measured).
    profiles = fastdds_profiles_file(log_dir, shared_memory)
    env = rosenv.child_environment(ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED='1',
                                   RMW_FASTRTPS_PUBLICATION_MODE='SYNCHRONOUS',
                                   FASTRTPS_DEFAULT_PROFILES_FILE=str(profiles),
                                   FASTDDS_DEFAULT_PROFILES_FILE=str(profiles))
    node_wrappers = dict(node_wrappers or {})
    node_env = dict(node_env or {})
    unknown = sorted((set(node_wrappers) | set(node_env)) - {'plant', 'controller', 'recorder'})
    if unknown:
        raise FlexcartError(f'unknown node {unknown[0]!r} in node_wrappers/node_env (plant, controller, recorder)')

    def wrap(name: str, argv: list[str]) -> list[str]:
        return [str(a) for a in node_wrappers.get(name, ())] + argv

    def env_of(name: str) -> dict:
        return dict(env, **{k: str(v) for k, v in node_env.get(name, {}).items()})

    procs: dict[str, _Proc] = {}
    codes: dict[str, int] = {}
    fault: dict = {}                   # a node that died mid-run (written beside the bag)
    failed, message = None, ''
    sim_time, wall_time = 0.0, 0.0
    tty = sys.stderr.isatty()
    printed = False
    deadline_extra = timeout if timeout is not None else max(120.0, 20.0 * duration + 60.0)
    if progress:
        print(f'flexcart run: {mode}, ROS_DOMAIN_ID={domain_id}, logs in {log_dir}', file=sys.stderr)
    try:
        if recording:
            meta = {'kp': kp, 'kd': kd, 'tau': tau, 'pd_form': pd_form, 'derivative_on': derivative_on,
                    'setpoint': setpoint, 'duration': duration, 'mode': mode, 'plant_rate': plant_rate,
                    'controller_rate': controller_rate, 'n_carts': params.n_carts,
                    'encoder_resolution': params.encoder_resolution,
                    'params_file': str(Path(params_file).resolve()) if params_file else '',
                    'plant_args': ' '.join(extra(plant_args)), 'controller_args': ' '.join(extra(controller_args))}
            # -X faulthandler: a crash of the recorder leaves its Python stack in recorder.log.
            argv = [sys.executable, '-X', 'faulthandler', '-m', 'flexcart_tools.recorder', '--bag', str(bag_path),
                    '--storage', storage]
            for k, v in meta.items():
                argv += ['--meta', f'{k}={v!r}' if isinstance(v, float) else f'{k}={v}']
            if namespace:
                argv += ['--namespace', namespace]
            procs['recorder'] = _Proc('recorder', wrap('recorder', argv), env_of('recorder'), log_dir)
        procs['controller'] = _Proc('controller', wrap('controller', [str(CONTROLLER_EXE)]
                                                       + ros_args(ctl_params, extra(controller_args))),
                                    env_of('controller'), log_dir, node=True)
        # All three start at once (their imports and discovery overlap). The plant waits for its
        # own readers (wait_subscribers) and the controller holds its lockstep commands until
        # motor_command has its readers; the controller's motor_command -> recorder match the
        # plant cannot see, so with a recorder the plant is created but does not spin until the
        # launcher opens its start gate (node_main.wait_start_gate), once the recorder reported
        # that match. (Discovery can take seconds on a loaded machine, and a realtime run would
        # otherwise miss its first commands in the bag.)
        gate_r = gate_w = None
        plant_env = env_of('plant')
        if recording:
            gate_r, gate_w = os.pipe()
            plant_env[START_GATE] = str(gate_r)
        try:
            procs['plant'] = _Proc('plant', wrap('plant', [str(PLANT_EXE)] + ros_args(plant_params, extra(plant_args))),
                                   plant_env, log_dir, node=True, pass_fds=(gate_r,) if recording else ())
        finally:
            if gate_r is not None:
                os.close(gate_r)
        if recording:
            command_topic = '/' + '/'.join(x for x in (namespace.strip('/'), 'motor_command') if x)
            t0 = time.monotonic()
            try:
                while command_topic not in procs['recorder'].matched:
                    for name in ('controller', 'plant'):
                        if procs[name].poll() is not None:
                            failed = name
                            message = procs[name].how_it_ended() + ' (at start-up)'
                            raise _Abort()
                    if procs['recorder'].poll() is not None or time.monotonic() - t0 > READY_TIMEOUT:
                        failed = 'recorder'
                        message = (procs['recorder'].how_it_ended() if procs['recorder'].poll() is not None
                                   else f'did not match {command_topic} within {READY_TIMEOUT:g} s'
                                   if procs['recorder'].ready.is_set() else 'did not get ready')
                        raise _Abort()
                    time.sleep(0.005)
                os.write(gate_w, b'1')
            finally:
                os.close(gate_w)
        plant = procs['plant']
        t_start = time.monotonic()
        last_print = 0.0
        ending = False
        while True:
            code = plant.poll()
            if code is not None:
                break
            if not ending and plant.progress >= duration - 0.5 / plant_rate:
                # The run is over (the final progress line comes after the last sample's publish,
                # and in lockstep after the controller's answer to it): the controller has nothing
                # left to answer, so it starts stopping now, beside the plant's own wait for
                # acknowledgements. Not the recorder: it records until the writers are gone.
                ending = True
                if 'controller' in procs:
                    procs['controller'].sample_cpu()
                    procs['controller'].interrupt()
            for name in ('controller', 'recorder'):
                if not ending and name in procs and procs[name].poll() is not None:
                    failed = name
                    message = _safe_stop(procs, name, mode, extra(plant_args), fault)
                    raise _Abort()
            for proc in procs.values():
                proc.sample_cpu()
            now = time.monotonic()
            if now - t_start > deadline_extra:
                failed, message = 'plant', f'no end after {deadline_extra:.0f} s wall (stalled?)'
                raise _Abort()
            if progress and now - last_print >= (0.5 if tty else 5.0):
                last_print = now
                printed = True
                print(f'\r  sim {plant.progress:7.2f} / {duration:g} s   wall {now - t_start:6.1f} s',
                      end='' if tty else '\n', file=sys.stderr, flush=True)
            time.sleep(0.02)
        wall_time = time.monotonic() - t_start
        plant.thread.join(timeout=2.0)
        sim_time = plant.progress
        if progress:
            print(f'\r  sim {sim_time:7.2f} / {duration:g} s   wall {wall_time:6.1f} s', file=sys.stderr)
            printed = False
        if code != 0:
            failed, message = 'plant', plant.how_it_ended(code)
            fault.update(node='plant', how=describe_exit(code), detected_unix_ns=time.time_ns())
    except _Abort:
        pass
    finally:
        if printed and tty:
            print(file=sys.stderr)
        # Writers first, their reader last: the plant (it may still run on an abort; it sends the
        # run's last messages and waits for their acknowledgement), then the controller (it
        # waits for its commands' acknowledgement too), then the recorder, which drains what it
        # was sent and closes the bag. Stopped together, a recorder that was behind (a loaded
        # machine) lost the tail of what the controller had sent: the controller's writer was
        # gone before it had repaired it (issue 17).
        gone = {}
        for name in ('plant', 'controller', 'recorder'):
            if name in procs:
                procs[name].sample_cpu()
                codes[name] = procs[name].stop()
                gone[name] = time.monotonic()
    t_gone = time.monotonic()
    if failed is None:
        for name in ('controller', 'recorder'):
            if codes.get(name, 0) != 0:
                failed, message = name, describe_exit(codes[name], procs[name].last_line())
                break
    if fault and bag_path is not None and bag_path.is_dir():
        write_fault(bag_path, dict(fault, mode=mode))
    result = RunResult(bag_path, codes, domain_id, mode, float(duration), sim_time, wall_time, log_dir,
                       failed, message, {name: p.cpu for name, p in procs.items()},
                       _sim_phase(procs.get('plant')))
    plant = procs.get('plant')
    if plant is not None and plant.first_progress is not None:
        result.startup_time = plant.first_progress - t_call
        result.shutdown_time = t_gone - plant.last_progress
        result.shutdown_events = {f'{name} gone': t - plant.last_progress for name, t in gone.items()}
    for name, proc in procs.items():
        result.startup_events[f'{name}: started'] = proc.started - t_call
        for marker, t in proc.seen.items():
            result.startup_events[f'{name}: {marker}'] = t - t_call
    if plant is not None and plant.first_progress is not None:
        result.startup_events['plant: first sample'] = plant.first_progress - t_call
    return result


def _sim_phase(plant) -> float:
    if plant is None or plant.first_progress is None or plant.last_progress is None:
        return 0.0
    return plant.last_progress - plant.first_progress


def _safe_stop(procs: dict, name: str, mode: str, plant_items, fault: dict) -> str:
    """`name` died mid-run: keep the plant and the recorder running through the safe-stop window
    (the plant's command_timeout drives its amplifier to 0 V, the carts come to rest, the recorder
    records it), fill `fault`, and return the message naming the node and how it ended."""
    detected_ns = time.time_ns()
    how = procs[name].how_it_ended()
    fault.update(node=name, how=describe_exit(procs[name].poll()), detected_unix_ns=detected_ns)
    plant, recorder = procs.get('plant'), procs.get('recorder')
    if name == 'recorder' or plant is None or plant.poll() is not None:
        return how
    if plant.first_progress is None:
        return how + ' (before the run started)'   # nothing moved: no safe stop to wait for
    window = safe_stop_window(mode, plant_items)
    t_end = time.monotonic() + window
    while time.monotonic() < t_end and plant.poll() is None and (recorder is None or recorder.poll() is None):
        for proc in procs.values():
            proc.sample_cpu()
        time.sleep(0.02)
    fault['safe_stop_window_s'] = window
    return f'{how}; plant and recorder kept running {window:g} s (safe stop) before the rest was stopped'


class _Abort(Exception):
    pass
