"""The floor of the graph's own message pattern: what a lockstep run could reach if the plant and
the controller did no work at all (bench/bench_graph.py runs it beside the graph and the bare
ping-pong floor).

The bare ping-pong (bench_graph's floor) is two messages a controller tick between two nodes.
A lockstep tick of the graph is more (1 kHz plant, 500 Hz controller, D = 2): the plant publishes
2 EncoderCounts, 2 PlantState and 1 /clock, the controller 1 MotorCommand; the controller reads
every EncoderCounts (and no /clock: the PD node runs without use_sim_time), the recorder reads
all four topics. Here stub nodes send exactly that, with the topics, message types, QoS and Fast DDS
profile of the graph (keep-all lockstep writers, flexcart_runtime.data_qos; the controller's
depth-100 encoder reader; the recorder's raw keep-all readers, polled every 20 ms at
SCHED_BATCH as flexcart_recorder takes them, every 5 ms composed as the composed process does),
and do nothing else: no rig step, no PD, no bag. The plant stub sends a tick's messages as the
plant does, serialized by flexcart_runtime.wire, in the plant's order (the tick's encoder sample
first), and waits for the command answering it; as the nodes, the stubs take EncoderCounts and
MotorCommand as the bytes that arrived and read them with flexcart_runtime.wire, and the
controller stub sends its command as a wire image.

  separate: three processes (plant, controller, recorder), the plant and the controller on the
            nodes' lockstep fast path (flexcart_runtime.direct_wait), as `flexcart run` runs them;
  composed: one process, one EventsExecutor (the plant's and the controller's callbacks), the
            recorder's take on a 20 ms timer of it, as `flexcart run --composed` runs them.

Each prints `pattern <s per controller tick>`; with `recorder=False` the recorder is left out.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STOP_SAMPLE = 2**62          # the plant stub's last message: the other stubs end on it
POLL_PERIOD = 0.02           # s, the recorder's poll period (flexcart_recorder's default)
COMPOSED_POLL_PERIOD = 0.005  # s, the composed process's (composed_graph.RECORDER_POLL_PERIOD)
TOPICS = ('encoder', 'plant_state', '/clock', 'motor_command')
# What the stubs send per controller tick (bench_graph checks it against every recorded graph bag:
# a lockstep bag of n ticks holds n * this + 1 of each, sample 0 included).
PER_TICK = {'/encoder': 2, '/plant_state': 2, '/clock': 1, '/motor_command': 1}


def _qos():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from flexcart_runtime.data_qos import data_qos
    return {'data': data_qos('lockstep', 1000),
            'command_reader': QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                         history=HistoryPolicy.KEEP_LAST),
            'encoder_reader': QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                         history=HistoryPolicy.KEEP_LAST),
            'recorder': QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                                   durability=DurabilityPolicy.VOLATILE)}


class PlantStub:
    """Publishes a tick's 5 messages, then waits for the MotorCommand of the tick's sample."""

    def __init__(self, node, qos, readers: int):
        from flexcart_msgs.msg import EncoderCounts, MotorCommand, PlantState
        from rosgraph_msgs.msg import Clock
        from flexcart_runtime import wire
        self.readers = readers
        self.pub_enc = node.create_publisher(EncoderCounts, 'encoder', qos['data'])
        self.pub_state = node.create_publisher(PlantState, 'plant_state', qos['data'])
        self.pub_clock = node.create_publisher(Clock, '/clock', qos['data'])
        self.read = lambda data: wire.read_motor_command(data, MotorCommand)
        # Through a lambda: the composed run replaces on_command.
        self.sub = node.create_subscription(MotorCommand, 'motor_command', lambda data: self.on_command(self.read(data)),
                                            qos['command_reader'], raw=True)
        self.enc_wire = wire.EncoderCountsWire(2, '/flexcart_plant#12345-0123abcd')
        self.state_wire = wire.PlantStateWire(2)
        self.clock = wire.clock
        self.tick = 0            # the tick sample awaiting its answer
        self.sent_at = 0.0

    def matched(self) -> bool:
        return (self.pub_enc.get_subscription_count() >= self.readers
                and self.pub_state.get_subscription_count() >= self.readers - 1
                and self.pub_clock.get_subscription_count() >= self.readers - 1
                and self.sub.get_publisher_count() >= 1)

    def send(self, tick: int) -> None:
        """The messages of samples tick - 1 and tick, the tick's encoder sample first."""
        self.tick = tick
        stamps = [divmod(max(k, 0) * 1_000_000, 1_000_000_000) for k in (tick, tick - 1)]
        self.pub_enc.publish(self._encoder(tick, stamps[0]))
        if tick > 0:
            self.pub_enc.publish(self._encoder(tick - 1, stamps[1]))
        self.pub_clock.publish(self.clock(*stamps[0]))
        if tick > 0:
            self.pub_state.publish(self._state(tick - 1, stamps[1]))
        self.pub_state.publish(self._state(tick, stamps[0]))
        self.sent_at = time.monotonic()

    def _encoder(self, k: int, stamp) -> bytes:
        return self.enc_wire.pack(*stamp, k, (1234, -567))

    def _state(self, k: int, stamp) -> bytes:
        return self.state_wire.pack(*stamp, max(k, 0), (0.01, 0.02), (0.1, 0.2), 0.1, 1.0, 0.1, 1.0,
                                    (False, False), False, 0, 0, 0, k - 2, 0.002)

    def on_command(self, msg) -> None:
        """The composed run's handler replaces this; the separate run takes commands itself."""

    def stop(self) -> None:
        from rclpy.duration import Duration
        self.pub_enc.publish(self._encoder(STOP_SAMPLE, (0, 0)))
        for pub in (self.pub_enc, self.pub_state, self.pub_clock):
            pub.wait_for_all_acked(Duration(seconds=5.0))


class ControllerStub:
    """Answers every tick sample (even sample numbers) at once with a MotorCommand."""

    def __init__(self, node, qos):
        from flexcart_msgs.msg import EncoderCounts, MotorCommand
        from flexcart_runtime import wire
        self.pub = node.create_publisher(MotorCommand, 'motor_command', qos['data'])
        self.sub = node.create_subscription(EncoderCounts, 'encoder', self.on_encoder, qos['encoder_reader'],
                                            raw=True)
        self.read = lambda data: wire.read_encoder_counts(data, EncoderCounts)
        self.cmd_wire = wire.MotorCommandWire('/flexcart_pd_controller#12345-0123abcd')
        self.stopped = False

    def on_encoder(self, data: bytes) -> None:
        msg = self.read(data)
        if msg.sample == STOP_SAMPLE:
            self.stopped = True
        elif msg.sample % 2 == 0:
            self.pub.publish(self.cmd_wire.pack(msg.sec, msg.nanosec, 1.0, msg.sample))


class RecorderStub:
    """Raw keep-all readers of the four topics, taken in batches (flexcart_recorder's take)."""

    def __init__(self, node, qos):
        from flexcart_msgs.msg import EncoderCounts, MotorCommand, PlantState
        from rosgraph_msgs.msg import Clock
        self.subs = [(node.create_subscription(cls, topic, lambda _raw: None, qos['recorder'], raw=True), cls)
                     for topic, cls in zip(TOPICS, (EncoderCounts, PlantState, Clock, MotorCommand))]
    def take_all(self) -> int:
        n = 0
        for sub, cls in self.subs:
            with sub.handle:
                while sub.handle.take_message(cls, True) is not None:
                    n += 1
        return n


def make_executor(kind: str):
    """rclpy's EventsExecutor ('events') or SingleThreadedExecutor (anything else)."""
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor()


def stop_process(proc, timeout: float) -> None:
    """Wait for a helper process to end by itself; kill it after `timeout` s."""
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _wait_matched(plant: PlantStub, spin) -> bool:
    end = time.monotonic() + 30.0
    while not plant.matched():
        spin()
        if time.monotonic() > end:
            print('pattern: no match within 30 s', flush=True)
            return False
    time.sleep(0.2)              # the readers' side of the matches, too
    return True


def _run_plant_separate(node, qos, ticks: int, warmup: int, readers: int) -> int:
    from flexcart_runtime.direct_wait import DirectWait
    plant = PlantStub(node, qos, readers)
    ex = make_executor('single')
    ex.add_node(node)
    waiter = DirectWait(node, plant.sub)
    try:
        if not _wait_matched(plant, lambda: ex.spin_once(timeout_sec=0.01)):
            return 1
        t0 = None
        for i in range(warmup + ticks):
            if i == warmup:
                t0 = time.perf_counter()
            plant.send(2 * i)
            while True:
                data = waiter.take(0.5)
                if data is not None and plant.read(data).sample == plant.tick:
                    break
                if data is None:         # lost to a late match in the warm-up: again
                    plant.send(2 * i)
        print(f'pattern {(time.perf_counter() - t0) / ticks!r}', flush=True)
        plant.stop()
        return 0
    finally:
        waiter.destroy()
        ex.remove_node(node)
        ex.shutdown()


def _run_controller_separate(node, qos) -> int:
    from flexcart_runtime.direct_wait import DirectWait
    ctl = ControllerStub(node, qos)
    ex = make_executor('single')
    ex.add_node(node)
    waiter = DirectWait(node, ctl.sub)
    slice_end = time.monotonic() + 0.02
    try:
        while not ctl.stopped:
            msg = waiter.take(0.1)
            if msg is not None:
                ctl.on_encoder(msg)
            if time.monotonic() > slice_end:     # as the nodes: back to the executor every 20 ms
                ex.spin_once(timeout_sec=0)
                slice_end = time.monotonic() + 0.02
        from rclpy.duration import Duration
        ctl.pub.wait_for_all_acked(Duration(seconds=5.0))
        return 0
    finally:
        waiter.destroy()
        ex.remove_node(node)
        ex.shutdown()


def _run_recorder_separate(node, qos, stop_file: Path) -> int:
    rec = RecorderStub(node, qos)
    while not stop_file.exists():
        if rec.take_all() < 200:
            time.sleep(POLL_PERIOD)
    rec.take_all()
    return 0


def _run_composed(node_factory, qos, ticks: int, warmup: int, recorder: bool) -> int:
    plant_node, ctl_node = node_factory('pattern_plant'), node_factory('pattern_controller')
    plant = PlantStub(plant_node, qos, 2 if recorder else 1)
    ControllerStub(ctl_node, qos)
    ex = make_executor('events')
    nodes = [plant_node, ctl_node]
    if recorder:
        rec_node = node_factory('pattern_recorder')
        rec = RecorderStub(rec_node, qos)
        driver = node_factory('pattern_driver')
        driver.create_timer(COMPOSED_POLL_PERIOD, rec.take_all)
        nodes += [driver]
    for n in nodes:
        ex.add_node(n)
    state = {'i': 0, 't0': None, 'done': False}

    def on_command(msg) -> None:
        if msg.sample != plant.tick or state['done']:
            return
        state['i'] += 1
        if state['i'] == warmup:
            state['t0'] = time.perf_counter()
        if state['i'] == warmup + ticks:
            state['done'] = True
            return
        plant.send(2 * state['i'])
    plant.on_command = on_command
    try:
        if not _wait_matched(plant, lambda: ex.spin_once(timeout_sec=0.01)):
            return 1
        plant.send(0)
        while not state['done']:
            ex.spin_once(timeout_sec=0.5)
            if not state['done'] and time.monotonic() - plant.sent_at > 0.5:
                plant.send(plant.tick)       # lost to a late match in the warm-up: again
        print(f'pattern {(time.perf_counter() - state["t0"]) / ticks!r}', flush=True)
        return 0
    finally:
        for n in nodes:
            ex.remove_node(n)
        ex.shutdown()


def exit_without_teardown(code: int) -> None:
    """End a bench worker once its figure is out, without destroying its node and participant.

    Fast DDS 2.14 can livelock in a participant's destruction: rmw's destroy_participant calls
    DomainParticipant::set_listener(nullptr), which spins at 100 % CPU (holding the GIL) while a
    receive thread that is processing another participant's departure waits for the listener's
    mutex (gdb of a ping-pong floor worker stuck for 267 s, 1 of 77 runs: its pong had exited at
    the same moment). The two workers of a floor end together, so their teardowns race every
    run; a worker's figure is printed by then, and its sockets go with the process."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def worker(role: str, ticks: int, warmup: int, recorder: bool, stop_file: str) -> int:
    """role: plant, controller, recorder (one process each) or composed (all in one)."""
    if role == 'recorder':
        from flexcart_recorder.recorder import set_cpu_policy
        set_cpu_policy('batch')
    import rclpy
    from rclpy.node import Node
    qos = _qos()
    rclpy.init()
    made = []

    def node_factory(name):
        made.append(Node(name))
        return made[-1]
    try:
        if role == 'composed':
            return _run_composed(node_factory, qos, ticks, warmup, recorder)
        node = node_factory(f'pattern_{role}')
        if role == 'plant':
            return _run_plant_separate(node, qos, ticks, warmup, 2 if recorder else 1)
        if role == 'controller':
            return _run_controller_separate(node, qos)
        return _run_recorder_separate(node, qos, Path(stop_file))
    except BaseException:
        for n in made:
            n.destroy_node()
        rclpy.try_shutdown()
        raise


def graph_environment(directory: Path, shared_memory: bool = False) -> dict:
    """A bench process's environment as the launcher gives the nodes theirs: a free domain of its
    own, the project's Fast DDS profile (written into `directory`, also its ROS log folder)."""
    from flexcart_tools.graph import rosenv
    from flexcart_tools.graph.launcher import pick_domain_id
    profiles = rosenv.fastdds_profiles_file(directory, shared_memory)
    return rosenv.child_environment(ROS_DOMAIN_ID=str(pick_domain_id()), PYTHONUNBUFFERED='1',
                                    RMW_FASTRTPS_PUBLICATION_MODE='SYNCHRONOUS',
                                    FASTRTPS_DEFAULT_PROFILES_FILE=str(profiles),
                                    FASTDDS_DEFAULT_PROFILES_FILE=str(profiles), ROS_LOG_DIR=str(directory))


def pattern_once(composed: bool, recorder: bool, ticks: int, warmup: int, cpu_latency_us: int) -> float:
    """s per controller tick of one run of the stubs, in the graph's environment and profile."""
    with tempfile.TemporaryDirectory(prefix='flexcart-pattern-') as d:
        env = graph_environment(Path(d))
        stop_file = Path(d) / 'stop'
        argv = [sys.executable, str(Path(__file__).resolve()), '--pattern-worker']
        common = [str(ticks), str(warmup), '1' if recorder else '0', str(stop_file), str(cpu_latency_us)]
        helpers = []
        if not composed:
            roles = ['controller'] + (['recorder'] if recorder else [])
            helpers = [subprocess.Popen(argv + [r] + common, env=env, stdout=subprocess.DEVNULL) for r in roles]
        try:
            out = subprocess.run(argv + ['composed' if composed else 'plant'] + common, env=env,
                                 capture_output=True, text=True, timeout=300)
        finally:
            stop_file.touch()
            for p in helpers:
                stop_process(p, 10)
        for line in out.stdout.splitlines():
            if line.startswith('pattern '):
                return float(line.split()[1])
        raise RuntimeError(f'pattern floor run failed (composed={composed}, recorder={recorder}): '
                           f'{out.stdout[-500:]} {out.stderr[-2000:]}')


def main(argv: list[str]) -> int:
    role, ticks, warmup, recorder, stop_file, latency = argv
    if int(latency) >= 0:
        from flexcart_runtime import realtime
        realtime.apply(0, False, cpu_latency_us=int(latency))
    exit_without_teardown(worker(role, int(ticks), int(warmup), recorder == '1', stop_file))


if __name__ == '__main__' and sys.argv[1:2] == ['--pattern-worker']:
    sys.exit(main(sys.argv[2:]))
