"""Start the rig graph as separate processes, follow the run through the ROS graph, stop it cleanly.

`run_graph(...)` is the one entry point (the `flexcart run` command, the demo and the ladder
call it). Processes: the recorder (if a bag is asked for), the PD controller, the plant (each
the installed executable, or `python -m flexcart_recorder.recorder`, with its arguments from
node_args), in the environment of `rosenv.child_environment()` on an isolated ROS domain unless
one is given. The launcher's watch (watcher.py: the nodes in the graph, the recorder's matches
and the plant's progress) runs in the recorder (`--report-fd`, its reports on a pipe), or,
without a bag, in the launcher's watcher process beside the plant. Node output goes to log
files (processes.py); the launcher reads none of it to follow the run.

Order: all start at once (imports and discovery overlap). The plant waits until its topics have
the expected subscribers (`wait_subscribers`), the controller until `motor_command` has them, so
no sample is published before every reader is matched. The plant is created but does not spin
until the launcher opens its start gate (node_main.wait_start_gate, a pipe): once the watch
follows the plant's progress and, with a recorder, the recorder reported that it matched the
controller's motor_command (which the plant cannot see; discovery can take seconds on a loaded
machine, and a realtime run would otherwise miss its first commands in the bag).
The plant ends the run itself after `duration` (lockstep and realtime); at its last sample
(PlantProgress.finished, in lockstep after the controller's answer to it) the controller gets
SIGINT, and the recorder once the plant and the controller are gone (each then SIGTERM, then
SIGABRT, for its threads' stacks in its log, then SIGKILL, while it does not go). Writers before their reader: the plant and the controller wait at
their end until their readers acknowledged what they sent, and a recorder that is behind (a
loaded machine) gets what it still lacks only from writers that still exist (issue 17).
A node that dies mid-run: safe_stop.py.
"""
from __future__ import annotations

import math
import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from flexcart_core.errors import FlexcartError

from . import node_args, rosenv
from .processes import NodeProcess, describe_exit, stops_held
from .rosenv import fastdds_profiles_file
from .safe_stop import safe_stop, write_fault
from .watcher import Watch, watcher_argv

START_GATE = 'FLEXCART_START_GATE'    # = flexcart_runtime.node_main.START_GATE
PLANT_EXE = rosenv.WS_INSTALL / 'flexcart_plant' / 'lib' / 'flexcart_plant' / 'plant_node'
CONTROLLER_EXE = rosenv.WS_INSTALL / 'flexcart_controller' / 'lib' / 'flexcart_controller' / 'pd_controller'
# Domain ids the launcher picks from: within the range Fast DDS maps to ports below the Linux
# ephemeral range (domain <= 101), away from 0 (the default everybody else uses).
DOMAIN_RANGE = (20, 101)
PROBED_PARTICIPANTS = 8        # participant indices whose ports pick_domain_id checks
READY_TIMEOUT = 30.0           # s for the recorder to subscribe and match motor_command
NODES = ('plant', 'controller', 'recorder')


@dataclass
class RunResult:
    """What a graph run left behind. returncodes: node name -> exit status."""
    bag_path: Path | None
    returncodes: dict[str, int]
    domain_id: int
    mode: str
    duration: float            # simulated s asked for
    sim_time: float            # simulated s reached (the plant's last progress message)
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


def _check_arguments(numbers: dict, duration, storage, mode, domain_id, params_file, bag) -> Path | None:
    """Raise FlexcartError on a bad argument; the bag's absolute path (None: no bag)."""
    for name, value in numbers.items():
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise FlexcartError(f'{name} must be a finite number, got {value!r}')
    if not duration > 0:
        raise FlexcartError(f'duration must be > 0 s, got {duration}')
    if storage not in ('mcap', 'sqlite3'):
        raise FlexcartError(f"storage must be 'mcap' or 'sqlite3', got {storage!r}")
    if mode not in ('lockstep', 'realtime'):
        raise FlexcartError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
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
        try:      # a folder can be made there (/sys takes none, even from root): before any node starts
            os.rmdir(tempfile.mkdtemp(dir=bag_path.parent, prefix='.flexcart-bag-check-'))
        except OSError as exc:
            raise FlexcartError(f'cannot create the bag in {bag_path.parent}: {exc.strerror}') from None
    return bag_path


def _pinned(argvs: dict) -> dict:
    placement = node_args.pinned_placement(os.sched_getaffinity(0))
    if placement is None:
        print('flexcart run: --pin-cpus needs two CPUs, this process may use one: not pinned', file=sys.stderr)
        return argvs
    return node_args.pin_arguments(argvs, placement)


def run_graph(kp: float, kd: float, setpoint: float, duration: float, *, mode: str = 'lockstep',
              bag: str | os.PathLike | None = None, domain_id: int | None = None,
              params_file: str | os.PathLike | None = None, n_carts: int | None = None,
              tau: float = 0.005, pd_form: str = 'filtered-derivative', derivative_on: str = 'error',
              plant_rate: float = 1000.0, controller_rate: float = 500.0,
              plant_args: dict | list | tuple = (), controller_args: dict | list | tuple = (),
              progress: bool | None = None, timeout: float | None = None,
              log_dir: str | os.PathLike | None = None, namespace: str = '',
              node_wrappers: dict | None = None, node_env: dict | None = None,
              shared_memory: bool = False, extra_readers: int = 0, storage: str = 'mcap',
              composed: bool = False, composed_executor: str = 'events', pin_cpus: bool = False) -> RunResult:
    """Run plant + PD controller (+ recorder) as separate processes for `duration` simulated s.

    kp (V/m), kd (V*s/m), setpoint (m, last cart, from its start position), duration (s > 0).
    plant_args / controller_args: extra node parameters, a dict or 'name:=value' strings.
    node_wrappers: node name ('plant', 'controller', 'recorder') -> argv prefix, e.g.
    ['ip', 'netns', 'exec', 'hostA'] to start that node on another (namespaced) host; node_env:
    node name -> extra environment variables (e.g. ROS_STATIC_PEERS) for that node only. The
    watcher (a run without a bag) runs with the plant's.
    shared_memory: let Fast DDS carry user data over shared memory (rosenv.fastdds_profiles:
    off by default, because a SIGKILLed node can then silence its peers for seconds).
    extra_readers: readers of `encoder` and `plant_state` besides the recorder and the controller
    (the live scope of `flexcart run --live`) that the plant waits for before its first sample.
    storage: the bag's rosbag2 storage, 'mcap' (default) or 'sqlite3'.
    composed: the lockstep graph as nodes of one child process and one executor instead
    (composed.py; composed_executor 'events' or 'single'); the same arguments, bag and result.
    pin_cpus: each node process on CPUs of its own (node_args.pinned_placement; separate
    processes only): faster on a quiet machine, much slower beside busy processes.
    Raises FlexcartError on bad arguments or when a node fails (naming it); returns RunResult.
    """
    t_call = time.monotonic()
    if domain_id is None:
        domain_id = pick_domain_id()
    bag_path = _check_arguments({'kp': kp, 'kd': kd, 'setpoint': setpoint, 'duration': duration, 'tau': tau},
                                duration, storage, mode, domain_id, params_file, bag)
    if composed:
        from .composed import check_composed
        check_composed(mode, composed_executor, node_wrappers, node_env, pin_cpus)
    unknown = sorted((set(node_wrappers or {}) | set(node_env or {})) - set(NODES))
    if unknown:
        raise FlexcartError(f'unknown node {unknown[0]!r} in node_wrappers/node_env (plant, controller, recorder)')
    log_dir = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(prefix='flexcart-run-'))
    log_dir.mkdir(parents=True, exist_ok=True)
    from flexcart_core.params import load_params
    params = load_params(params_file, n_carts=n_carts)
    plant_items, controller_items = node_args.param_items(plant_args), node_args.param_items(controller_args, 'controller')
    node_args.check_extra_items('plant', plant_items, pin_cpus)
    node_args.check_extra_items('controller', controller_items, pin_cpus)
    readers = 2 if bag_path is not None else 1
    clock_readers = int(bag_path is not None)     # the recorder's: nothing else of the run reads /clock
    argvs = {'plant': [str(PLANT_EXE)] + node_args.ros_args(node_args.plant_parameters(
                 params, mode, duration, plant_rate, controller_rate, readers + int(extra_readers), clock_readers,
                 params_file),
                 plant_items, namespace),
             'controller': [str(CONTROLLER_EXE)] + node_args.ros_args(node_args.controller_parameters(
                 params, mode, kp, kd, tau, pd_form, derivative_on, setpoint, plant_rate, controller_rate,
                 readers), controller_items, namespace)}
    if bag_path is None:
        argvs['watcher'] = watcher_argv(sys.executable, namespace)
    else:
        meta = {'kp': kp, 'kd': kd, 'tau': tau, 'pd_form': pd_form, 'derivative_on': derivative_on,
                'setpoint': setpoint, 'duration': duration, 'mode': mode, 'plant_rate': plant_rate,
                'controller_rate': controller_rate, 'n_carts': params.n_carts,
                'encoder_resolution': params.encoder_resolution,
                'params_file': str(Path(params_file).resolve()) if params_file else '',
                'plant_args': ' '.join(plant_items), 'controller_args': ' '.join(controller_items)}
        argvs['recorder'] = node_args.recorder_argv(bag_path, storage, meta, namespace)
    if pin_cpus:
        argvs = _pinned(argvs)
    graph_run = _GraphRun
    if composed:
        from .composed import ComposedRun, composed_argv
        graph_run = ComposedRun
        argvs = {'composed': composed_argv(sys.executable, argvs, composed_executor, namespace)}
    run = graph_run(mode, float(duration), domain_id, log_dir, bag_path, namespace, plant_items,
                    sys.stderr.isatty() if progress is None else progress,
                    timeout if timeout is not None else max(120.0, 20.0 * duration + 60.0), t_call)
    return run.run(argvs, _environments(domain_id, log_dir, shared_memory, node_env or {}), node_wrappers or {})


def _environments(domain_id: int, log_dir: Path, shared_memory: bool, node_env: dict) -> dict:
    """Process name -> environment (the watcher gets the plant's: it runs beside it)."""
    # Synchronous publication: Fast DDS writes in the publishing thread instead of handing every
    # message to its asynchronous thread (less CPU per message at kHz rates, measured).
    profiles = fastdds_profiles_file(log_dir, shared_memory)
    env = rosenv.child_environment(ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED='1',
                                   RMW_FASTRTPS_PUBLICATION_MODE='SYNCHRONOUS',
                                   FASTRTPS_DEFAULT_PROFILES_FILE=str(profiles),
                                   FASTDDS_DEFAULT_PROFILES_FILE=str(profiles))
    out = {name: dict(env, **{k: str(v) for k, v in node_env.get(name, {}).items()}) for name in NODES}
    out['watcher'] = out['plant']
    return out


def _pump_lines(fd: int, on_line) -> None:
    with open(fd, encoding='utf-8', errors='replace') as stream:
        for line in stream:
            on_line(line)


class _Abort(Exception):
    pass


class _GraphRun:
    """One run of the graph: start, open the gate, follow, stop, and what it left behind."""

    def __init__(self, mode, duration, domain_id, log_dir, bag_path, namespace, plant_items, progress,
                 deadline, t_call):
        self.mode, self.duration, self.domain_id, self.log_dir = mode, duration, domain_id, log_dir
        self.bag_path, self.namespace, self.plant_items = bag_path, namespace, plant_items
        self.progress, self.deadline, self.t_call = progress, deadline, t_call
        self.procs: dict[str, NodeProcess] = {}
        self.watch = Watch()
        self.watcher: NodeProcess | None = None     # the watcher process (a run without a recorder)
        self.reports: threading.Thread | None = None  # reads the recorder's watch reports
        self.codes: dict[str, int] = {}
        self.gone: dict[str, float] = {}
        self.fault: dict = {}                   # a node that died mid-run (written beside the bag)
        self.failed, self.message = None, ''
        self.sim_time = self.wall_time = 0.0
        self.printed = False                    # a progress line is on the terminal, unfinished

    def run(self, argvs: dict, envs: dict, wrappers: dict) -> RunResult:
        if self.progress:
            print(f'flexcart run: {self.mode}, ROS_DOMAIN_ID={self.domain_id}, logs in {self.log_dir}',
                  file=sys.stderr)
        stopped = False
        try:
            gate_w = self._start(argvs, envs, wrappers)
            try:
                self._wait_until_ready()
                os.write(gate_w, b'1')
            finally:
                os.close(gate_w)
            self._follow()
        except _Abort:
            pass
        except BaseException:     # Ctrl-C, SIGTERM: _result is never reached
            stopped = True
            raise
        finally:
            if self.printed:
                print(file=sys.stderr)
            with stops_held():
                self._stop_all()
            if stopped:
                # A node that had died before the stop (during its safe stop, say) still leaves
                # its record beside the bag, and a word on the terminal.
                self._write_fault()
                if self.fault:
                    print(f'flexcart run: before the stop, the {self.fault.get("node")} had failed: '
                          f'{self.fault.get("how")}', file=sys.stderr)
        return self._result(time.monotonic())

    def _write_fault(self) -> None:
        if self.fault and self.bag_path is not None and self.bag_path.is_dir():
            write_fault(self.bag_path, dict(self.fault, mode=self.mode))

    def _start(self, argvs: dict, envs: dict, wrappers: dict) -> int:
        """Start every process (the plant with its start gate closed); the gate's write end."""
        def wrap(name, argv):
            return [str(a) for a in wrappers.get(name, ())] + argv
        if 'recorder' in argvs:
            self._start_recorder(wrap('recorder', argvs['recorder']), envs['recorder'])
        self.procs['controller'] = NodeProcess('controller', wrap('controller', argvs['controller']),
                                               envs['controller'], self.log_dir, hold_signals=True)
        if 'watcher' in argvs:
            self.watcher = NodeProcess('watcher', wrap('plant', argvs['watcher']), envs['watcher'], self.log_dir,
                                       hold_signals=True, on_line=self.watch.on_line, stdin=subprocess.PIPE)
        gate_r, gate_w = os.pipe()
        try:
            self.procs['plant'] = NodeProcess('plant', wrap('plant', argvs['plant']),
                                              dict(envs['plant'], **{START_GATE: str(gate_r)}), self.log_dir,
                                              hold_signals=True, pass_fds=(gate_r,))
        except BaseException:
            os.close(gate_w)
            raise
        finally:
            os.close(gate_r)
        return gate_w

    def _start_recorder(self, argv: list[str], env: dict) -> None:
        """The recorder, hosting the launcher's watch: its reports come on a pipe (its write end
        only in the recorder, so the pipe ends when the recorder does)."""
        report_r, report_w = os.pipe()
        try:
            self.procs['recorder'] = NodeProcess('recorder', argv + ['--report-fd', str(report_w)], env,
                                                 self.log_dir, pass_fds=(report_w,))
        except BaseException:
            os.close(report_r)
            raise
        finally:
            os.close(report_w)
        self.reports = threading.Thread(target=_pump_lines, args=(report_r, self.watch.on_line), daemon=True)
        self.reports.start()

    def _abort(self, name: str, message: str):
        self.failed, self.message = name, message
        raise _Abort()

    def _wait_until_ready(self) -> None:
        """Until the watch follows the plant and the recorder (if any) matched motor_command."""
        command_topic = '/' + '/'.join(x for x in (self.namespace.strip('/'), 'motor_command') if x)
        recorder = self.procs.get('recorder')
        watch = self.watch
        t0 = time.monotonic()
        while not (watch.following.is_set() and (recorder is None or command_topic in watch.recorder_matched)):
            for name in ('controller', 'plant'):
                if self.procs[name].poll() is not None:
                    self._abort(name, self.procs[name].how_it_ended() + ' (at start-up)')
            if self.watcher is not None and self.watcher.poll() is not None:
                self._abort('watcher', self.watcher.how_it_ended() + ' (at start-up)')
            waited = time.monotonic() - t0
            if recorder is not None and command_topic not in watch.recorder_matched and (
                    recorder.poll() is not None or waited > READY_TIMEOUT):
                self._abort('recorder', recorder.how_it_ended() if recorder.poll() is not None
                            else f'did not match {command_topic} within {READY_TIMEOUT:g} s'
                            if watch.recorder_topics is not None else 'did not get ready')
            if waited > self.deadline:
                self._abort('plant', f'its progress did not reach the launcher within {self.deadline:.0f} s')
            time.sleep(0.005)
        watch.events['plant: start gate opened'] = time.monotonic()

    def _follow(self) -> None:
        """From the gate's opening to the plant's exit: progress, a node that dies, a stall."""
        plant, watch = self.procs['plant'], self.watch
        t_start, last_print = time.monotonic(), 0.0
        ending = False
        while (code := plant.poll()) is None:
            if not ending and watch.finished.is_set():
                # The run is over (the final progress message comes after the last sample's
                # publish, and in lockstep after the controller's answer to it): the controller
                # has nothing left to answer, so it starts stopping now, beside the plant's own
                # wait for acknowledgements. Not the recorder: it records until the writers are
                # gone (_stop_all).
                ending = True
                if 'controller' in self.procs:
                    self.procs['controller'].sample_cpu()
                    self.procs['controller'].interrupt()
                if self.watcher is not None:
                    self.watcher.interrupt()     # it reported all there is to follow
            for name in ('controller', 'recorder'):
                if not ending and name in self.procs and self.procs[name].poll() is not None:
                    self._abort(name, safe_stop(self.procs, watch.started, name, self.mode,
                                                self.plant_items, self.fault))
            if not ending and self.watcher is not None and self.watcher.poll() is not None:
                # the run can no longer be followed
                self._abort('watcher', self.watcher.how_it_ended() + ' (mid-run)')
            for proc in self.procs.values():
                proc.sample_cpu()
            now = time.monotonic()
            if now - t_start > self.deadline:
                self._abort('plant', f'no end after {self.deadline:.0f} s wall (stalled?)')
            if self.progress:
                last_print = self.print_progress(now, t_start, last_print)
            time.sleep(0.02)
        self.wall_time = time.monotonic() - t_start
        if code == 0:
            watch.finished.wait(2.0)    # the watcher's report of the last sample may trail the exit
        self.sim_time = watch.time
        if self.progress:
            print(f'\r  sim {self.sim_time:7.2f} / {self.duration:g} s   wall {self.wall_time:6.1f} s', file=sys.stderr)
            self.printed = False
        if code != 0:
            self.failed, self.message = 'plant', plant.how_it_ended(code)
            self.fault.update(node='plant', how=describe_exit(code), detected_unix_ns=time.time_ns())

    def print_progress(self, now: float, t_start: float, last_print: float) -> float:
        """The progress line every 0.5 s on a terminal (rewritten in place), every 5 s otherwise;
        when it was printed last."""
        tty = sys.stderr.isatty()
        if now - last_print < (0.5 if tty else 5.0):
            return last_print
        self.printed = tty
        print(f'\r  sim {self.watch.time:7.2f} / {self.duration:g} s   wall {now - t_start:6.1f} s',
              end='' if tty else '\n', file=sys.stderr, flush=True)
        return now

    def _stop_all(self) -> None:
        # Writers first, their reader last: the plant (it may still run on an abort; it sends the
        # run's last messages and waits for their acknowledgement), then the controller (it waits
        # for its commands' acknowledgement too), then the recorder, which drains what it was
        # sent and closes the bag. Stopped together, a recorder that was behind (a loaded machine)
        # lost the tail of what the controller had sent: the controller's writer was gone before
        # it had repaired it (issue 17). The watcher goes beside them.
        watcher = threading.Thread(target=self.watcher.stop) if self.watcher is not None else None
        if watcher is not None:
            watcher.start()
        for name in ('plant', 'controller', 'recorder'):
            if name in self.procs:
                self.procs[name].sample_cpu()
                self.codes[name] = self.procs[name].stop()
                self.gone[name] = time.monotonic()
        if watcher is not None:
            watcher.join()
        if self.reports is not None:
            self.reports.join(timeout=2.0)   # the recorder is gone: its pipe is at its end

    def _result(self, t_gone: float) -> RunResult:
        if self.failed is None:
            for name in ('controller', 'recorder'):
                if self.codes.get(name, 0) != 0:
                    self.failed = name
                    # how_it_ended: a node that had to be aborted is named hung, with its stacks
                    self.message = self.procs[name].how_it_ended(self.codes[name])
                    break
        self._write_fault()
        watch = self.watch
        result = RunResult(self.bag_path, self.codes, self.domain_id, self.mode, self.duration, self.sim_time,
                           self.wall_time, self.log_dir, self.failed, self.message,
                           {name: p.cpu for name, p in self.procs.items()})
        if watch.started:
            result.sim_wall_time = watch.last_progress - watch.first_progress
            result.startup_time = watch.first_progress - self.t_call
            result.shutdown_time = t_gone - watch.last_progress
            result.shutdown_events = {f'{name} gone': t - watch.last_progress for name, t in self.gone.items()}
            watch.events['plant: first sample'] = watch.first_progress
        processes = dict(self.procs, **({'watcher': self.watcher} if self.watcher is not None else {}))
        for name, proc in processes.items():
            result.startup_events[f'{name}: started'] = proc.started - self.t_call
        for event, t in dict(watch.events).items():
            result.startup_events[event] = t - self.t_call
        return result
