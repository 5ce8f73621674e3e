"""Benchmark of the node graph (separate processes, Fast DDS on loopback), beside its floor.

The floor, measured first in the same run: a bare ping-pong of the project's own messages (one
node publishes EncoderCounts k and waits for the MotorCommand answering k, the other answers each
at once; reliable QoS depth 10; 3000 round trips after 300 warm-up), in the graph's environment
and Fast DDS profile (user data over UDP), with rclpy's SingleThreadedExecutor, its
EventsExecutor and the nodes' direct-wait fast path, in two processes and in one (both nodes in
one executor), and over shared memory beside UDP so that the transport's cost shows; the
EventsExecutor's two-process UDP case also with its processes pinned to two CPUs and to one
(PLACEMENTS: the unpinned floor is bimodal by where the scheduler puts them). A 500 Hz
lockstep tick is one round trip, so a floor's speed is 2 ms / round trip, and every graph speed
is printed as a share of each floor. Also per round the floor of the graph's own message
pattern (pattern_floor.py: stub nodes that send and read exactly the graph's messages, with its
QoS, and do nothing else: 5 messages from the plant and 1 from the controller per tick, with and
without the recorder's readers, in three processes and composed in one); every lockstep figure
is also printed as a share of the pattern floor of its shape. The machine is shared and its speed drifts within minutes:
only ratios measured side by side compare (the load average is printed at start and end).
The floor's processes hold the same CPU wake-up latency request as the graph's nodes
(`--cpu-latency-us`, default 0 us as the nodes' cpu_latency_us; -1: none for both), so that floor
and graph run on a machine in the same state (the request makes the floor ~2x faster here).

Lockstep (1 kHz plant / 500 Hz controller): simulated seconds per wall second with and without
the recorder, per node executor, and of the composed graph (`flexcart run --composed`: the three
nodes in one process and one executor, beside the one-process floor of that executor) (FLEXCART_EXECUTOR; `-nofast` = without the direct-wait fast
path), each run --repeats times (the median is the figure), start-up (run_graph's call to the
plant's first sample) and shutdown (last sample to every process gone), CPU per process, and
where the time of one controller tick goes. Realtime: achieved rates of encoder and
motor_command, period jitter p50/p99, encoder-to-command age p50/p99 (also in floor round trips),
messages lost, CPU per process. The lockstep part ends with one line per target of issue 10
(items 2, 3 and 5): the run's figure, the target, met or not.

The graph runs that issue 10's ratio targets name (separate with the recorder, default nodes;
composed with the recorder) also get their floor measured right before and right after each of
them (BESIDE): this host's CPU changes speed within seconds, and a round's floors ran a minute
or more earlier. Their ratios are printed both ways, over the rounds' floors and over the floor
beside each run (the mean of the two floor speeds).

    python bench/bench_graph.py [--lockstep-seconds 10] [--repeats 3] [--realtime-seconds 60]
                                [--executors events single] [--composed-executors events]
                                [--floor-round-trips 3000] [--cpu-latency-us 0] [--busy-loops 2]
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))

from flexcart_tools.bags import load_run  # noqa: E402
from flexcart_tools.graph.launcher import run_graph  # noqa: E402
from realtime_run import busy_loops, stop_busy_loops  # noqa: E402
import pattern_floor  # noqa: E402

KP, KD, STEP = 20.0, 1.0, 0.01


# ---------------------------------------------------------------- the floor (bare ping-pong)
# One node publishes EncoderCounts k and waits for the MotorCommand answering k; the other
# answers each at once. Reliable QoS depth 10, `spin_once` loops, in the Fast DDS profile and
# environment the graph runs in (each case in a process of its own, started like the nodes).
FLOOR_ROUND_TRIPS, FLOOR_WARMUP = 3000, 300
# A ping-pong whose answer does not come for this long is given up and run again once, with new
# processes. (The run that once ended in the 300 s timeout was not silent: its ping had printed its
# figure and hung in its teardown, see pattern_floor.exit_without_teardown.)
FLOOR_SILENCE_S, FLOOR_ATTEMPTS = 10.0, 2
FLOOR_EXECUTORS = ('single', 'events', 'direct')
_STOP_SAMPLE = 2**63


def _floor_worker(role: str, kind: str, n: int, warmup: int, cpu_latency_us: int, cpu: int | None) -> int:
    """role: 'ping' (prints 'floor <s per round trip>'), 'pong', or 'both' (one process).
    cpu_latency_us >= 0: hold the CPU wake-up latency request the graph's nodes hold (their
    cpu_latency_us), so that floor and graph run on a machine in the same state. cpu: run every
    thread of the process on that CPU alone (set before rclpy starts any: threads inherit it)."""
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    if cpu_latency_us >= 0:
        from flexcart_runtime import realtime
        realtime.apply(0, False, cpu_latency_us=cpu_latency_us)
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from flexcart_msgs.msg import EncoderCounts, MotorCommand
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
    rclpy.init()
    ex = pattern_floor.make_executor(kind)     # 'direct': a SingleThreadedExecutor beside the fast path
    nodes, done = [], {'last': -1, 'stop': False}
    if role in ('pong', 'both'):
        pong = Node('floor_pong')
        pub_c = pong.create_publisher(MotorCommand, 'floor_command', qos)

        def answer(msg):
            if msg.sample == _STOP_SAMPLE:
                done['stop'] = True
                return
            cmd = MotorCommand()
            cmd.header.stamp = msg.header.stamp
            cmd.sample = msg.sample
            pub_c.publish(cmd)
        sub_e = pong.create_subscription(EncoderCounts, 'floor_encoder', answer, qos)
        nodes.append(pong)
    if role in ('ping', 'both'):
        ping = Node('floor_ping')
        pub_e = ping.create_publisher(EncoderCounts, 'floor_encoder', qos)

        def got(msg):
            done['last'] = msg.sample
        sub = ping.create_subscription(MotorCommand, 'floor_command', got, qos)
        nodes.append(ping)
    for node in nodes:
        ex.add_node(node)
    waiters = []

    def step_with(node, subscription, callback):
        # kind 'direct': wait outside the executor (flexcart_runtime.direct_wait), as the nodes'
        # lockstep fast path does; otherwise one executor round.
        if kind != 'direct' or role == 'both':
            return lambda: ex.spin_once(timeout_sec=0.1)
        from flexcart_runtime.direct_wait import DirectWait
        waiter = DirectWait(node, subscription)
        waiters.append(waiter)

        def step():
            msg = waiter.take(0.1)
            if msg is not None:
                callback(msg)
        return step
    try:
        if role == 'pong':
            step = step_with(pong, sub_e, answer)
            while not done['stop']:
                step()
            return 0
        step = step_with(ping, sub, got)
        t_match = time.monotonic() + 30.0
        while pub_e.get_subscription_count() < 1 or sub.get_publisher_count() < 1:
            ex.spin_once(timeout_sec=0.01)
            if time.monotonic() > t_match:
                print('floor: no match within 30 s', flush=True)
                return 1
        enc = EncoderCounts()
        enc.counts = [0, 0]
        t0 = None
        for k in range(warmup + n):
            if k == warmup:
                t0 = time.perf_counter()
            enc.sample = k
            pub_e.publish(enc)
            sent = first = time.monotonic()
            while done['last'] != k:
                step()
                if time.monotonic() - sent > 0.5:   # lost to a late match in the warm-up: again
                    pub_e.publish(enc)
                    sent = time.monotonic()
                    if sent - first > FLOOR_SILENCE_S:
                        print(f'floor: no answer to sample {k} for {FLOOR_SILENCE_S:g} s', flush=True)
                        return 1
        print(f'floor {(time.perf_counter() - t0) / n!r}', flush=True)
        enc.sample = _STOP_SAMPLE
        pub_e.publish(enc)
        from rclpy.duration import Duration
        pub_e.wait_for_all_acked(Duration(seconds=1.0))
        return 0
    except BaseException:
        # Torn down only on an error: a finished worker ends without it (main(), see
        # pattern_floor.exit_without_teardown: ping and pong end together, and a participant
        # destroyed while the other departs can livelock in Fast DDS).
        for waiter in waiters:
            waiter.destroy()
        for node in nodes:
            ex.remove_node(node)
            node.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown()
        raise


FLOOR_N = FLOOR_ROUND_TRIPS  # --floor-round-trips, for the floors measured beside a run
CPU_LATENCY_US = 0      # --cpu-latency-us: the nodes' default request (-1: none), the floor's too


# Where the scheduler puts the two processes of the ping-pong decides its speed here: on
# different CPUs a sample wakes a thread on an idle (polling) CPU, on one CPU the answer waits for
# a context switch. Unpinned, a run settles in one of the two and stays: the two-process floor is
# bimodal from run to run (2-core VM: 0.054-0.058 ms apart, 0.070-0.077 together, 0.055-0.098
# unpinned). So the floor is also measured with both placements forced, beside the unpinned one
# that the graph's figures are judged by: the graph's three processes on two CPUs always share one.
_CPUS = sorted(os.sched_getaffinity(0))[:2]          # the first two CPUs this process may use
PLACEMENTS = {'apart': (_CPUS[0], _CPUS[-1]), 'together': (_CPUS[0], _CPUS[0])}  # -> (CPU of ping, of pong)


def floor_once(kind: str, processes: int, shared_memory: bool, n: int, warmup: int,
               placement: str | None = None) -> float:
    """s per round trip of one ping-pong run (processes 1 or 2), in the graph's environment;
    placement (2 processes): pin them as PLACEMENTS says, None: where the scheduler puts them."""
    for attempt in range(1, FLOOR_ATTEMPTS + 1):
        try:
            return _floor_attempt(kind, processes, shared_memory, n, warmup, placement)
        except RuntimeError as exc:
            if attempt == FLOOR_ATTEMPTS:
                raise
            print(f'  {exc} -- once more', flush=True)


def _floor_attempt(kind: str, processes: int, shared_memory: bool, n: int, warmup: int,
                   placement: str | None) -> float:
    with tempfile.TemporaryDirectory(prefix='flexcart-floor-') as d:
        env = pattern_floor.graph_environment(Path(d), shared_memory)
        argv = [sys.executable, str(Path(__file__).resolve()), '--floor-worker']
        common = [kind, str(n), str(warmup), str(CPU_LATENCY_US)]
        cpu_ping, cpu_pong = (str(c) for c in PLACEMENTS[placement]) if placement else ('-', '-')
        pong = None
        if processes == 2:
            pong = subprocess.Popen(argv + ['pong'] + common + [cpu_pong], env=env, stdout=subprocess.DEVNULL)
        try:
            try:
                out = subprocess.run(argv + ['ping' if pong else 'both'] + common + [cpu_ping], env=env,
                                     capture_output=True, text=True, timeout=300)
            except subprocess.TimeoutExpired:
                raise RuntimeError(f'floor run failed ({kind}, {processes} proc): no end within 300 s') from None
        finally:
            if pong is not None:
                pattern_floor.stop_process(pong, 5)
        for line in out.stdout.splitlines():
            if line.startswith('floor '):
                return float(line.split()[1])
        raise RuntimeError(f'floor run failed ({kind}, {processes} proc): {out.stdout[-500:].strip()} '
                           f'{out.stderr[-2000:].strip()}')


# (executor, processes, transport): 'udp apart' / 'udp together' are UDP with the two processes
# pinned (PLACEMENTS; only where there are two CPUs to pin to).
FLOOR_CASES = [(k, 2, 'udp') for k in FLOOR_EXECUTORS] \
    + [('events', 2, f'udp {p}') for p in PLACEMENTS if len(_CPUS) == 2] \
    + [(k, 2, 'shm') for k in ('single', 'events')] + [(k, 1, 'udp') for k in FLOOR_EXECUTORS if k != 'direct']
FLOOR_RUNS: dict = {c: [] for c in FLOOR_CASES}


def floor_round(n: int, warmup: int) -> None:
    """One run of every floor case (the rounds interleave with the graph runs)."""
    for c in FLOOR_CASES:
        placement = c[2].split()[1] if ' ' in c[2] else None
        FLOOR_RUNS[c].append(floor_once(c[0], c[1], c[2] == 'shm', n, warmup, placement))


def floor_summary() -> dict:
    """(executor, processes, transport) -> median s per round trip, printed."""
    out = {}
    names = {'single': 'SingleThreadedExecutor', 'events': 'EventsExecutor',
             'direct': 'direct wait (fast path)'}
    for c in FLOOR_CASES:
        runs = FLOOR_RUNS[c]
        med = float(np.median(runs))
        out[c] = med
        where = '2 processes' if c[1] == 2 else '1 process  '
        tr = {'udp': 'UDP (the graph\'s profile)', 'shm': 'shared memory', 'udp apart': 'UDP, pinned to 2 CPUs',
              'udp together': 'UDP, pinned to 1 CPU'}[c[2]] if c[1] == 2 else 'one participant'
        print(f'  {names[c[0]]:>23}, {where}, {tr:>25}: median {1e3 * med:.3f} ms per round trip '
              f'= {2e-3 / med:.2f}x as a 500 Hz lockstep (runs: '
              + ', '.join(f'{1e3 * x:.3f}' for x in runs) + ' ms)')
    return out


def _rounds(ratios) -> str:
    return ", ".join(f"{x:.2f}" for x in ratios)


def _round_by_round(ratios) -> str:
    """'round by round <median> (rounds: a, b, c)': each round's figure over its own round's floor."""
    return f'round by round {np.median(ratios):.2f} (rounds: {_rounds(ratios)})'


# The floor of the graph's own message pattern (pattern_floor.py: stub nodes that send what the
# graph sends, and do nothing else), per round beside the bare ping-pong: (composed, recorder).
PATTERN_CASES = [(False, False), (False, True), (True, False), (True, True)]
PATTERN_RUNS: dict = {c: [] for c in PATTERN_CASES}
PATTERN_TICKS, PATTERN_WARMUP = 5000, 300


def pattern_round() -> None:
    for c in PATTERN_CASES:
        PATTERN_RUNS[c].append(pattern_floor.pattern_once(c[0], c[1], PATTERN_TICKS, PATTERN_WARMUP,
                                                          CPU_LATENCY_US))


def _pattern_name(case) -> str:
    return ('composed (1 process, EventsExecutor)' if case[0] else 'separate (3 processes, direct wait)') \
        + (', with recorder' if case[1] else ', without recorder')


def pattern_summary() -> dict:
    """(composed, recorder) -> median s per controller tick of the stubs, printed."""
    out = {}
    for c in PATTERN_CASES:
        runs = PATTERN_RUNS[c]
        out[c] = med = float(np.median(runs))
        print(f'  {_pattern_name(c)}: median {1e3 * med:.3f} ms per controller tick = {2e-3 / med:.2f}x '
              f'real time (runs: ' + ', '.join(f'{2e-3 / x:.2f}x' for x in runs) + ')')
    return out


def pattern_comparison() -> None:
    """Every graph figure over the pattern floor of its shape, overall and round by round."""
    for label, median in RESULTS.items():
        if 'busy' in label:
            continue
        case = (label.startswith('composed'), 'with recorder' in label)
        rounds = BY_ROUND[label]
        ratios = [v / (2e-3 / PATTERN_RUNS[case][i]) for i, v in rounds.items()]
        floor = 2e-3 / float(np.median(PATTERN_RUNS[case]))
        print(f'  {label}: {median:.2f}x = {median / floor:.2f} of its pattern floor ({floor:.2f}x); '
              + _round_by_round(ratios))


# The floors items 2 and 3 of issue 10 name, for each recorded pattern: separate -> the
# two-process EventsExecutor ping-pong (and the same pinned apart), composed -> the one-process one.
CEILING_FLOORS = {(False, True): [('events', 2, 'udp'), ('events', 2, 'udp apart')],
                  (True, True): [('events', 1, 'udp')]}


def pattern_ceiling(floors: dict) -> list[str]:
    """Each recorded pattern floor as a share of the bare floor its target is set against, overall
    and round by round: no node code that sends the graph's messages gets past it on this machine
    (stubs that do no work at all), so a target share above it cannot be met here."""
    lines = []
    for case, names in CEILING_FLOORS.items():
        if not PATTERN_RUNS[case]:
            continue
        tick = float(np.median(PATTERN_RUNS[case]))       # s per controller tick
        parts = []
        for name in names:
            if name not in floors:
                continue
            # pattern speed over floor speed = the floor's s per round trip over the pattern's s per tick
            rounds = [f / p for p, f in zip(PATTERN_RUNS[case], FLOOR_RUNS[name])]
            parts.append(f'{floors[name] / tick:.2f} of {name[0]} {name[1]}p {name[2]} '
                         f'({2e-3 / floors[name]:.2f}x); ' + _round_by_round(rounds))
        lines.append(f'  {_pattern_name(case)}: {2e-3 / tick:.2f}x = ' + '; '.join(parts))
    return lines


# Issue 10's targets for the lockstep graph: (what, the figure's label, the floor it is a share of
# or None for x real time, the least it must be). The default `flexcart run` nodes are the
# SingleThreadedExecutor ones.
TARGETS = (('item 2: separate, with recorder, default nodes', 'with recorder, single executor', None, 5.0),
           ('item 2: the same over the two-process EventsExecutor floor', 'with recorder, single executor',
            ('events', 2, 'udp'), 0.6),
           ('item 3: composed, with recorder', 'composed, with recorder, events executor', None, 20.0))
STARTUP_TARGET_S, SHUTDOWN_TARGET_S = 1.5, 0.5      # item 5, per configuration (median of its runs)
# The runs whose floor is also measured right before and right after them: graph label -> floor case.
BESIDE = {'with recorder, single executor': ('events', 2, 'udp'),
          'composed, with recorder, events executor': ('events', 1, 'udp')}
BESIDE_RUNS: dict = {}  # graph label -> [(floor s per round trip before, speed, floor s per round trip after)]


def _figure(value: float, meets) -> str:
    """`value` with 2 decimals, or as many more (up to 6) as it takes for the printed figure to be
    on the same side of its target as the value (`meets`: the target's test): 0.597, not 0.60, for
    a ratio that misses 0.6."""
    for digits in range(2, 7):
        text = f'{value:.{digits}f}'
        if meets(float(text)) == meets(value):
            return text
    return text


def target_verdicts(results: dict, floors: dict, startup: dict) -> list[str]:
    """One line per target of issue 10 that this run measured: the figure, the target, met or not
    (a ratio target whose runs had their floor measured beside them, BESIDE_RUNS, gets a second
    line over that floor). results: label -> median x real time; floors: case -> median s per
    round trip; startup: label -> [(start-up s, shutdown s)] of its runs."""
    lines = []
    for what, label, floor, least in TARGETS:
        if label not in results or (floor is not None and floor not in floors):
            continue
        def at_least(v, least=least):
            return v >= least
        if floor is None:
            value = results[label]
            shown = f'{_figure(value, at_least)}x, target >= {least:g}x'
        else:
            value = results[label] / (2e-3 / floors[floor])
            shown = f'{_figure(value, at_least)}, target >= {least:g}'
        lines.append(f'  {what}: {shown}: ' + ('met' if at_least(value) else 'NOT met'))
        if label in BESIDE_RUNS and BESIDE[label] == floor:    # a ratio target, its floor beside each run
            value = float(np.median(beside_ratios(label)))
            lines.append(f'  {what}, over the floor measured beside each run: '
                         f'{_figure(value, at_least)}, target >= {least:g}: '
                         + ('met' if at_least(value) else 'NOT met'))
    for what, k, most in (('start-up', 0, STARTUP_TARGET_S), ('shutdown', 1, SHUTDOWN_TARGET_S)):
        if not startup:
            break
        def at_most(v, most=most):
            return v <= most
        slowest = max(float(np.median([run[k] for run in runs])) for runs in startup.values())
        lines.append(f"  item 5: {what}, the slowest configuration's median {_figure(slowest, at_most)} s, "
                     f'target <= {most:g} s: ' + ('met' if at_most(slowest) else 'NOT met'))
    return lines


def compute_cost(ticks: int = 5000) -> float:
    """Wall s per controller tick of the pure core: 2 Rig steps + 1 PD update."""
    from flexcart_core.pd import DiscretePD
    from flexcart_core.params import load_params
    from flexcart_core.rig import Rig
    rig = Rig(load_params())
    pd = DiscretePD(KP, KD)
    t0 = time.perf_counter()
    for _ in range(ticks):
        u = pd.update(STEP, rig.counts[-1] * 2.275e-5)
        rig.step(u)
        rig.step(u)
    return (time.perf_counter() - t0) / ticks


def plant_side_costs(n: int = 3000) -> dict:
    """Wall s, in this process, of what the plant does per sample besides waiting: a rig step,
    building the sample's messages, publishing encoder and plant_state with no subscriber."""
    import rclpy
    from flexcart_plant.plant_node import PlantNode
    rclpy.init()
    node = PlantNode()
    try:
        out = {}
        t0 = time.perf_counter()
        for _ in range(n):
            node.rig.step(1.0)
        out['rig step'] = (time.perf_counter() - t0) / n
        t0 = time.perf_counter()
        for _ in range(n):
            stamp_ns = node._sample_stamp_ns()
            enc = node._encoder_message(stamp_ns, controller_tick=True)
            st = node._state_message(stamp_ns, node.rig.sample, node.rig.state_values())
        out['build messages'] = (time.perf_counter() - t0) / n
        t0 = time.perf_counter()
        for _ in range(n):
            node.pub_encoder.publish(enc)
            node.pub_state.publish(st)
        out['publish encoder + plant_state, no subscriber'] = (time.perf_counter() - t0) / n
        return out
    finally:
        node.destroy_node()
        rclpy.shutdown()


def lockstep_run(seconds: float, bag: Path | None, executor: str | None, i: int = 0,
                 composed: bool = False, busy: int = 0, pinned: bool = False) -> float | None:
    """One lockstep run; its speed (x real time), or None when it failed. composed: the graph as
    nodes of one process and one executor (`flexcart run --composed`), `executor` its executor.
    busy: busy-loop processes running beside it (start-up and shutdown under load). pinned:
    `flexcart run --pin-cpus`."""
    label = ('composed, ' if composed else '') + ('with' if bag else 'without') + ' recorder' \
        + (f', {executor} executor' if executor else '') + (', --pin-cpus' if pinned else '') \
        + (f', {busy} busy loops' if busy else '')
    loops = busy_loops(busy)
    try:
        if label not in BESIDE:
            return _lockstep_run(seconds, bag, executor, i, composed, label, pinned)
        case = BESIDE[label]
        before = floor_once(case[0], case[1], False, FLOOR_N, FLOOR_WARMUP)
        speed = _lockstep_run(seconds, bag, executor, i, composed, label, pinned)
        after = floor_once(case[0], case[1], False, FLOOR_N, FLOOR_WARMUP)
        if speed is not None:
            BESIDE_RUNS.setdefault(label, []).append((before, speed, after))
            print(f'    beside it, the {case[0]} {case[1]}p floor: {2e-3 / before:.2f}x before, '
                  f'{2e-3 / after:.2f}x after: this run = {beside_ratios(label)[-1]:.2f} of their mean')
        return speed
    finally:
        stop_busy_loops(loops)


def beside_ratios(label: str) -> list[float]:
    """Each run's speed over the mean speed of the floor measured right before and right after it."""
    return [speed / ((2e-3 / before + 2e-3 / after) / 2) for before, speed, after in BESIDE_RUNS[label]]


def process_life(r, name: str) -> float | None:
    """s from a node process's start to its exit, by run_graph's own events (None if one is missing).
    Its CPU seconds include the imports, so a share of the first-to-last-sample span alone (a
    fraction of a second here) came out at 180-200 % for the one-threaded composed process."""
    started = r.startup_events.get(f'{name}: started')
    gone = r.shutdown_events.get(f'{name} gone')
    if started is None or gone is None:
        return None
    return r.startup_time + r.sim_wall_time + gone - started


def _lockstep_run(seconds, bag, executor, i, composed, label, pinned):
    env = {'FLEXCART_EXECUTOR': executor.split('-')[0]} if executor and not composed else {}
    if executor and executor.endswith('-nofast'):
        env['FLEXCART_DIRECT_WAIT'] = '0'
    more = {'composed': True, 'composed_executor': executor} if composed else {}
    latency = [f'cpu_latency_us:={CPU_LATENCY_US}']
    r = run_graph(KP, KD, STEP, seconds, mode='lockstep', bag=bag, progress=False,
                  plant_args=latency, controller_args=latency,
                  node_env={'plant': env, 'controller': env} if env else None, pin_cpus=pinned, **more)
    if not r.ok:
        print(f'  {label}: run failed: {r.failed}: {r.message}')
        return None
    if r.sim_wall_time <= 0:
        # The watcher's plant_progress keeps only the latest message: a run shorter than its first
        # take has no first-to-last-sample span.
        print(f'  {label}: too short to time (the first and the last sample reached the watcher at once); '
              f'left out, use a longer --lockstep-seconds')
        return None
    speed = r.sim_time / r.sim_wall_time
    STARTUP.setdefault(label, []).append((r.startup_time, r.shutdown_time))
    EVENTS.append(r.startup_events)
    DOWN.append(r.shutdown_events)
    ticks = r.sim_time * 500
    cpu = ', '.join(f'{k} {v:.2f} s' + (f' ({100 * v / life:.0f} % of its life)' if (life := process_life(r, k)) else '')
                    for k, v in r.cpu_seconds.items())
    print(f'  {label}: {r.sim_time:g} sim s in {r.sim_wall_time:.2f} wall s '
          f'(first to last sample) = {speed:.2f}x real time; {1e3 * r.sim_wall_time / ticks:.3f} ms wall per '
          f'controller tick; start-up (run_graph to the first sample) {r.startup_time:.2f} s, shutdown '
          f'(last sample to every process gone) {r.shutdown_time:.2f} s; {load()}')
    print(f'    CPU, start-up included: {cpu}')
    if bag:
        d = load_run(bag)
        print(f'    bag: {d.samples}, complete {d.complete}, problems {d.problems or "none"}')
        expected = {t: n * int(round(ticks)) + 1 for t, n in pattern_floor.PER_TICK.items()}
        if any(d.samples.get(t) != n for t, n in expected.items()):
            print(f'    NOTE: the pattern floor sends other messages than this graph ({expected}): its figures do '
                  f'not apply (bench/pattern_floor.py PER_TICK)')
    RUNS.setdefault(label, []).append(speed)
    BY_ROUND.setdefault(label, {})[i] = speed
    return speed


def lockstep_round(seconds: float, bag_dir: Path, i: int, executors, composed_executors=(),
                   busy: int = 0) -> None:
    for executor in executors:
        for recorder in (False, True):
            bag = bag_dir / f'lockstep-{executor}-{i}' if recorder else None
            lockstep_run(seconds, bag, executor, i)
    if busy:
        # `flexcart run` as a user starts it (default executor, recorder) on a loaded machine.
        lockstep_run(seconds, bag_dir / f'lockstep-busy-{i}', None, i, busy=busy)
    # The opt-in placement (flexcart run --pin-cpus), quiet and loaded: it wins on the first only.
    lockstep_run(seconds, bag_dir / f'lockstep-pinned-{i}', None, i, pinned=True)
    if busy:
        lockstep_run(seconds, bag_dir / f'lockstep-pinned-busy-{i}', None, i, busy=busy, pinned=True)
    for executor in composed_executors:
        for recorder in (False, True):
            bag = bag_dir / f'composed-{executor}-{i}' if recorder else None
            lockstep_run(seconds, bag, executor, i, composed=True)


def lockstep_summary() -> None:
    for label, speeds in RUNS.items():
        median = float(np.median(speeds))
        RESULTS[label] = median
        print(f'  => {label}: median {median:.2f}x real time '
              f'(min {min(speeds):.2f}x, max {max(speeds):.2f}x, {len(speeds)} runs)')


def composed_summary(fl: dict) -> None:
    """The composed graph against the one-process floor of its executor (both nodes in one
    executor, one participant), overall and round by round."""
    for label, median in RESULTS.items():
        if not label.startswith('composed'):
            continue
        kind = label.rsplit(', ', 1)[1].split()[0]
        case = (kind, 1, 'udp')
        rounds = BY_ROUND[label]
        ratios = [v / (2e-3 / FLOOR_RUNS[case][i]) for i, v in rounds.items()]
        print(f'  {label}: median {median:.2f}x real time = {median / (2e-3 / fl[case]):.2f} of the one-process '
              f'{kind} floor ({2e-3 / fl[case]:.1f}x); ' + _round_by_round(ratios))


RUNS: dict = {}        # graph configuration -> speeds of its runs
BY_ROUND: dict = {}    # graph configuration -> round -> speed
STARTUP: dict = {}     # graph configuration -> (start-up s, shutdown s) of its runs
EVENTS: list = []      # RunResult.startup_events of every graph run
DOWN: list = []        # RunResult.shutdown_events of every graph run
RESULTS: dict = {}     # graph figure -> median speed (x real time)


def load() -> str:
    return 'load average ' + ' '.join(Path('/proc/loadavg').read_text().split()[:3])


def _period_stats(stamps_s: np.ndarray, nominal: float) -> str:
    dt = np.diff(stamps_s)
    jitter = np.abs(dt - nominal) * 1e3
    return (f'rate {1.0 / np.mean(dt):.1f} Hz ({100 * (1 / np.mean(dt) * nominal - 1):+.2f} %), '
            f'jitter p50 {np.percentile(jitter, 50):.3f} ms p99 {np.percentile(jitter, 99):.3f} ms, '
            f'max period {1e3 * dt.max():.1f} ms')


def realtime(seconds: float, bag: Path, floor_rt: float) -> None:
    r = run_graph(KP, KD, STEP, seconds, mode='realtime', bag=bag, progress=False)
    if not r.ok:
        print(f'  realtime run failed: {r.failed}: {r.message}')
        return
    d = load_run(bag)
    enc, cmd, st = d.encoder, d.command, d.state
    # Skip the first 2 s (controller start-up, discovery).
    e_mask = enc['t'] > 2.0
    # ... and the commands after the plant's last sample (the controller runs on until stopped).
    c_mask = (cmd['t'] > 2.0) & (cmd['t'] <= enc['t'][-1])
    print(f'  {r.sim_time:g} s of plant samples in {r.wall_time:.2f} s wall')
    print(f'  encoder:       {_period_stats(enc["t"][e_mask], 1e-3)}')
    print(f'  motor_command: {_period_stats(cmd["t"][c_mask], 2e-3)}')
    stamp_of = dict(zip(enc['sample'].tolist(), enc['t'].tolist()))
    ages = np.array([tc - stamp_of[k] for tc, k in zip(cmd['t'][c_mask], cmd['sample'][c_mask]) if k in stamp_of])
    print(f'  encoder-to-command age: p50 {1e3 * np.percentile(ages, 50):.3f} ms, '
          f'p99 {1e3 * np.percentile(ages, 99):.3f} ms, max {1e3 * ages.max():.3f} ms; p50 = '
          f'{np.percentile(ages, 50) / floor_rt:.1f} and p99 = {np.percentile(ages, 99) / floor_rt:.1f} '
          f'two-process EventsExecutor floor round trips')
    for name, s in (('encoder', enc['sample']), ('plant_state', st['sample'])):
        expected = int(s[-1] - s[0] + 1)
        print(f'  lost {name}: {expected - s.size} of {expected} (recorder side)')
    timed_out = int(np.count_nonzero(st['timed_out'][st['t'] > 1.0]))
    print(f'  plant samples at 0 V for command timeout after the first second: {timed_out}')
    cpu = ', '.join(f'{k} {100 * v / r.wall_time:.0f} %' for k, v in r.cpu_seconds.items())
    print(f'  CPU per process (of one core): {cpu}')


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == '--floor-worker':
        role, kind, n, warmup, latency, cpu = sys.argv[2:8]
        pattern_floor.exit_without_teardown(_floor_worker(role, kind, int(n), int(warmup), int(latency),
                                                          None if cpu == '-' else int(cpu)))
    ap = argparse.ArgumentParser()
    ap.add_argument('--lockstep-seconds', type=float, default=10.0)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--realtime-seconds', type=float, default=60.0)
    ap.add_argument('--floor-round-trips', type=int, default=FLOOR_ROUND_TRIPS)
    ap.add_argument('--executors', nargs='*', default=['events', 'single'],
                    help='node executors to run the lockstep graph with (FLEXCART_EXECUTOR; a suffix '
                         '-nofast turns the direct-wait fast path off, e.g. events-nofast)')
    ap.add_argument('--composed-executors', nargs='*', default=['events'],
                    help='executors of the composed lockstep graph (`flexcart run --composed`: one '
                         'process, one executor), events and/or single; none to leave it out')
    ap.add_argument('--busy-loops', type=int, default=2,
                    help='busy-loop processes beside one more recorded run per round (default executor), '
                         'for start-up and shutdown under load; 0: none')
    ap.add_argument('--cpu-latency-us', type=int, default=0,
                    help="the CPU wake-up latency request (PM QoS, /dev/cpu_dma_latency) held by the "
                         "floor's processes and the graph's nodes (their cpu_latency_us; 0 = the nodes' "
                         "default); -1: none, the machine as it idles by itself")
    args = ap.parse_args()
    global CPU_LATENCY_US, FLOOR_N
    CPU_LATENCY_US, FLOOR_N = args.cpu_latency_us, args.floor_round_trips
    if args.composed_executors == ['none']:
        args.composed_executors = []
    tmp = Path(tempfile.mkdtemp(prefix='flexcart-bench-graph-'))
    print(f'start: {load()} (2 cores); CPU wake-up latency request of the floor and the nodes: '
          + ('none' if CPU_LATENCY_US < 0 else f'{CPU_LATENCY_US} us'))
    cost = compute_cost()
    print(f'pure compute per controller tick (2 rig steps + PD): {1e6 * cost:.1f} us '
          f'(alone it would run {2e-3 / cost:.0f}x real time)')
    plant = plant_side_costs()
    print('plant, per sample, in this process: ' + ', '.join(f'{k} {1e6 * v:.1f} us' for k, v in plant.items()))
    # Rounds: the floor cases, then every graph configuration, once each; medians over the rounds.
    for i in range(args.repeats):
        print(f'round {i + 1} of {args.repeats} ({load()}):')
        floor_round(args.floor_round_trips, FLOOR_WARMUP)
        if args.lockstep_seconds > 0:
            pattern_round()
            lockstep_round(args.lockstep_seconds, tmp, i, args.executors, args.composed_executors,
                           args.busy_loops)
    print(f'floor: bare ping-pong of EncoderCounts/MotorCommand, {args.floor_round_trips} round trips after '
          f'{FLOOR_WARMUP} warm-up, median of {args.repeats} runs each (one per round):')
    fl = floor_summary()
    if args.lockstep_seconds > 0:
        print(f"pattern floor: the graph's messages sent by stub nodes that do nothing else "
              f'(bench/pattern_floor.py), {PATTERN_TICKS} controller ticks after {PATTERN_WARMUP} warm-up, '
              f'median of {args.repeats} runs each (one per round):')
        pattern_summary()
        print('lockstep 1 kHz / 500 Hz (separate processes), medians over the rounds:')
        lockstep_summary()
        own = 2 * sum(plant.values()) + cost / 2
        composed_summary(fl)
        for label, median in RESULTS.items():
            if 'with recorder' not in label or 'busy' in label:
                continue
            tick = 2e-3 / median
            pattern = float(np.median(PATTERN_RUNS[(label.startswith('composed'), True)]))
            print(f'  where a controller tick goes ({label}, median): {1e3 * tick:.3f} ms wall = '
                  f'{1e3 * pattern:.3f} ms its messages alone (the pattern floor: 6 publishes, their '
                  f'deliveries to the controller and the recorder, the wake-ups) + {1e3 * (tick - pattern):.3f} ms '
                  f'the nodes\' own work (the plant\'s Python for 2 samples + the PD alone: {1e3 * own:.3f} ms '
                  f'in this process; the rest: the recorder\'s ordering and writing, the nodes\' callbacks '
                  f'and message conversions)')
        for label, pairs in STARTUP.items():
            ups, downs = zip(*pairs)
            print(f'  {label}: start-up, run_graph to the first plant sample: median {np.median(ups):.2f} s '
                  f'(min {min(ups):.2f}, max {max(ups):.2f}, {len(ups)} runs); shutdown, last sample to every '
                  f'process gone: median {np.median(downs):.2f} s (max {max(downs):.2f})')
        if STARTUP:
            print('  where start-up goes (median s after run_graph\'s call, over the runs that have the event):')
            names = sorted({k for e in EVENTS for k in e}, key=lambda k: np.median([e[k] for e in EVENTS if k in e]))
            for k in names:
                vals = [e[k] for e in EVENTS if k in e]
                print(f'    {np.median(vals):5.2f} s  {k}  ({len(vals)} runs, max {max(vals):.2f})')
            print('  where shutdown goes (median s after the last sample): ' + ', '.join(
                f'{k} {np.median([d[k] for d in DOWN if k in d]):.2f} s'
                for k in ('plant gone', 'controller gone', 'recorder gone') if any(k in d for d in DOWN)))
        print(f'graph speed as a share of the floor (floor speed = 2 ms / round trip), {load()}:')
        for label, speed in RESULTS.items():
            parts = []
            for (kind, procs, tr), rt in fl.items():
                parts.append(f'{speed / (2e-3 / rt):.2f} of {kind} {procs}p {tr}')
            print(f'  {label}: {speed:.2f}x = ' + ', '.join(parts))
        print('graph speed as a share of its message-pattern floor (the same messages, no work in the nodes):')
        pattern_comparison()
        print('the ceiling: the recorded pattern floors as a share of the floors the targets name (what '
              'no node code sending these messages can pass here):')
        for line in pattern_ceiling(fl):
            print(line)
        print('same, round by round (each graph run over the floor run of its own round), median:')
        for label, rounds in BY_ROUND.items():
            parts = []
            for case in [c for c in FLOOR_CASES if c[1] == 2 and c[0] != 'direct']:
                ratios = [v / (2e-3 / FLOOR_RUNS[case][i]) for i, v in rounds.items()]
                parts.append(f'{np.median(ratios):.2f} of {case[0]} {case[1]}p {case[2]} '
                             f'(rounds: {_rounds(ratios)})')
            print(f'  {label}: ' + '; '.join(parts))
        print('beside each run (its floor measured right before and right after it; the ratio over the mean '
              'of the two floor speeds):')
        for label, runs in BESIDE_RUNS.items():
            kind, procs, _ = BESIDE[label]
            swings = [max(b, a) / min(b, a) for b, _, a in runs]
            print(f'  {label}: median {np.median(beside_ratios(label)):.2f} of the {kind} {procs}p floor '
                  f'(runs: {_rounds(beside_ratios(label))}; floor after over before, slower over faster: '
                  f'{_rounds(swings)})')
        print("issue 10's targets in this run (medians of the rounds):")
        for line in target_verdicts(RESULTS, fl, STARTUP):
            print(line)
    if args.realtime_seconds > 0:
        print(f'realtime {args.realtime_seconds:g} s:')
        realtime(args.realtime_seconds, tmp / 'realtime', fl[('events', 2, 'udp')])
    print(f'end: {load()}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
