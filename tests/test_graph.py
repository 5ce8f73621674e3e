"""End-to-end: `launcher.run_graph` starts plant, controller and recorder as separate processes.

Gains Kp = 20 V/m, Kd = 1 V*s/m with a 1 cm step: the PD asks at most ~1.9 V (no saturation) and
the linear loop settles in ~1.3 s without overshoot, well inside the spec (Ts < 5 s, OS < 10 %,
|sse| < 5 %). Each run picks its own random ROS domain, so this can run next to another graph.
"""
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flexcart_core.params import load_params
from flexcart_tools.bags import load_run
from flexcart_tools.analysis import analyze_run
from flexcart_core.errors import FlexcartError
from flexcart_tools.graph.launcher import run_graph
from flexcart_core.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
KP, KD, STEP = 20.0, 1.0, 0.01
DURATION = 6.0


@pytest.fixture(scope='module')
def lockstep_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp('graph') / 'run'
    result = run_graph(KP, KD, STEP, DURATION, mode='lockstep', bag=bag, progress=False)
    assert result.ok, f'{result.failed}: {result.message}'
    return result


def test_lockstep_graph_records_complete_bag_that_meets_the_spec(lockstep_bag):
    assert lockstep_bag.returncodes == {'recorder': 0, 'controller': 0, 'plant': 0}
    data = load_run(lockstep_bag.bag_path)
    assert data.complete and data.problems == []
    n = int(DURATION * 1000) + 1
    # A sample the controller has not answered within republish_period (0.5 s wall: discovery
    # on a loaded machine) is published again and answered again; load_run keeps one of each.
    extra = data.samples['/encoder'] - n
    assert 0 <= extra <= 10
    # diagnostics: each node's report every second of wall time, and its final one
    assert data.samples.pop('/diagnostics') >= 2
    assert data.samples == {'/encoder': n + extra, '/plant_state': n, '/motor_command': n // 2 + 1 + extra,
                            '/clock': n // 2 + 1}
    assert np.array_equal(data.encoder['sample'], np.arange(n))
    summary = analyze_run(data, STEP)
    info = summary['stepinfo']
    assert info['SettlingTime'] < 5.0 and info['Overshoot'] < 10.0 and abs(summary['sse']) < 0.05
    assert all(summary['meets_spec'].values())
    assert summary['peaks']['voltage'] <= 5.0


def test_the_launcher_follows_the_run_through_the_graph_not_the_node_logs(lockstep_bag):
    """Issue 16 item 5: readiness and progress come from the ROS graph (the watcher's reports of
    the nodes, recorder_status and plant_progress); the nodes' output only goes to their logs."""
    events = lockstep_bag.startup_events
    for key in ('plant: in the graph', 'controller: in the graph', 'recorder: in the graph',
                'recorder: subscribed', 'recorder: matched /motor_command', 'watcher: following the plant'):
        assert key in events, sorted(events)
    # The gate opens once the recorder matched the controller's commands and the watcher follows
    # the plant; the first sample comes after it.
    gate = events['plant: start gate opened']
    assert events['recorder: matched /motor_command'] <= gate
    assert events['watcher: following the plant'] <= gate <= events['plant: first sample']
    assert lockstep_bag.sim_time == DURATION
    assert 0 < lockstep_bag.sim_wall_time < lockstep_bag.wall_time
    plant_log = (lockstep_bag.log_dir / 'plant.log').read_text()
    assert 'plant up' in plant_log and 'progress ' not in plant_log
    # With a bag the recorder hosts the watch: no watcher process starts beside the nodes.
    assert 'watcher: started' not in events and not (lockstep_bag.log_dir / 'watcher.log').exists()


def test_a_run_without_a_bag_is_followed_by_the_watcher_process(tmp_path):
    """No recorder to host the watch: the launcher's watcher starts beside the plant, follows it
    from before the gate to the last sample, and is gone with the rest."""
    # 5 s, not 1 s: the watcher reports a node when the ROS graph lists it (the node's
    # ros_discovery_info, which can come a few hundred ms after its endpoints matched), and the
    # gate does not wait for that; a 1 s lockstep run (~0.2 s wall once the plant no longer
    # imports scipy) ended before the watcher had listed the controller in 1 of 5 suites.
    result = run_graph(KP, KD, STEP, 5.0, mode='lockstep', progress=False, log_dir=tmp_path / 'logs')
    assert result.ok, f'{result.failed}: {result.message}'
    assert result.bag_path is None and result.sim_time == 5.0
    events = result.startup_events
    for key in ('watcher: started', 'plant: in the graph', 'controller: in the graph'):
        assert key in events, sorted(events)
    assert 'recorder: subscribed' not in events
    assert events['watcher: following the plant'] <= events['plant: start gate opened'] <= events['plant: first sample']
    assert (tmp_path / 'logs' / 'watcher.log').exists()


def test_lockstep_graph_equals_offline_rig_simulation_sample_for_sample(lockstep_bag):
    data = load_run(lockstep_bag.bag_path)
    sim = simulate(load_params(), KP, KD, setpoint=STEP, duration=DURATION, fidelity='rig')
    n = data.encoder['sample'].size
    assert sim.counts.shape[0] == n
    assert np.array_equal(data.encoder['counts'], sim.counts)
    assert np.array_equal(data.state['position'], sim.position)
    assert np.array_equal(data.state['current'], sim.current)
    # command[k] of the simulation is the command in force from sample k on: the graph's
    # MotorCommand answering tick k.
    assert np.array_equal(data.command['voltage'], sim.command[data.command['sample']])


def test_lockstep_graph_is_deterministic_two_runs_bit_identical_whichever_executor_spins_the_nodes(tmp_path):
    # One run per node executor (FLEXCART_EXECUTOR: the SingleThreadedExecutor is the default,
    # the EventsExecutor a choice): the handshake, not the executor, orders the run.
    runs = []
    for name in ('single', 'events'):
        env = {'FLEXCART_EXECUTOR': name}
        result = run_graph(KP, KD, STEP, 1.5, mode='lockstep', bag=tmp_path / name, progress=False,
                           node_env={'plant': env, 'controller': env})
        assert result.ok, f'{result.failed}: {result.message}'
        spun_by = {'single': 'SingleThreadedExecutor', 'events': 'EventsExecutor'}[name]
        for node in ('plant', 'controller'):
            assert f'spun by {spun_by}' in (result.log_dir / f'{node}.log').read_text(), node
        runs.append(load_run(result.bag_path))
    a, b = runs
    # Message counts may differ by a re-published (duplicate) encoder sample or its duplicate
    # answer when a wall-clock hiccup delays an answer; the data, de-duplicated, may not.
    assert a.problems == [] and b.problems == [], (a.problems, b.problems)
    assert a.samples['/plant_state'] == b.samples['/plant_state'] == 1501, (a.samples, b.samples)
    for part in ('encoder', 'state', 'command'):
        pa, pb = getattr(a, part), getattr(b, part)
        for key in pa:
            if isinstance(pa[key], np.ndarray):
                assert pa[key].tobytes() == pb[key].tobytes(), f'{part}.{key} differs'


def test_the_pd_node_runs_without_sim_time_and_the_plant_waits_for_the_recorders_clock_reader_alone(tmp_path):
    """The PD node reads no clock (its ticks are the samples it answers), so `flexcart run` gives
    it no use_sim_time: no /clock reader (rclpy's TimeSource) in the controller, and the plant
    waits for the recorder's alone. Read from the command lines the launcher starts (each node
    through a wrapper that writes its argv, then execs it), and the run still records it all."""
    wrappers = {name: ['sh', '-c', f'printf "%s\\n" "$@" > {tmp_path / name}.argv; exec "$@"', 'sh']
                for name in ('plant', 'controller')}
    result = run_graph(KP, KD, STEP, 0.5, bag=tmp_path / 'bag', progress=False, node_wrappers=wrappers)
    assert result.ok, f'{result.failed}: {result.message}'
    controller = (tmp_path / 'controller.argv').read_text().splitlines()
    plant = (tmp_path / 'plant.argv').read_text().splitlines()
    assert 'mode:=lockstep' in controller and not any(a.startswith('use_sim_time') for a in controller)
    assert 'wait_subscribers:=2' in plant and 'wait_clock_subscribers:=1' in plant
    assert load_run(result.bag_path).samples['/clock'] == 251   # sample 0, then every 2 ms


def test_run_with_a_bad_plant_parameter_fails_naming_the_plant_and_the_parameter():
    result = run_graph(KP, KD, STEP, 1.0, plant_args=['masses:=[0.96, -1.0]'], progress=False)
    assert not result.ok and result.failed == 'plant'
    assert 'masses' in result.message


def test_flexcart_run_cli_reports_failed_node_in_one_line_and_exits_2(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'run', '--kp', '20', '--kd', '1', '--duration', '1',
                           '--controller-arg', 'encoder_timeout:=-1.0'], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith('flexcart:')]
    assert len(lines) == 1 and 'controller failed' in lines[0] and 'encoder_timeout' in lines[0]
    assert 'Traceback' not in proc.stderr


def test_flexcart_run_refuses_a_plant_argument_the_plant_does_not_have(tmp_path):
    # A typo in --plant-arg ran a normal graph without the setting, and exit 0.
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'run', '--kp', '20', '--kd', '1', '--duration', '1',
                           '--plant-arg', 'encoder_nosie:=2'], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith('flexcart:')]
    assert len(lines) == 1 and 'plant failed' in lines[0], proc.stderr
    assert 'parameter encoder_nosie: no such parameter' in lines[0] and 'did you mean encoder_noise?' in lines[0]
    assert 'Traceback' not in proc.stderr


def test_the_controller_limits_the_setpoint_by_the_travel_of_the_run_s_rig(tmp_path):
    """A rig with 0.3 m of travel (end stops at +-0.15 m) leaves +-0.13 m for the setpoint. The
    controller judged it by the shipped rig's 0.814 m: a 0.3 m step drove both carts into the
    end stops (sse 50 %), exit 0."""
    rig = (ROOT / 'ros2_ws/src/flexcart_core/flexcart_core/config/rig.yaml').read_text()
    short = tmp_path / 'short.yaml'
    short.write_text('\n'.join('travel: 0.3' if ln.startswith('travel:') else ln for ln in rig.splitlines()))
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'run', '--kp', '20', '--kd', '1', '--duration', '0.2',
                           '--setpoint', '0.14', '--params', str(short)],
                          capture_output=True, text=True, timeout=120, env=env)
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith('flexcart:')]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert 'controller failed' in lines[0] and 'setpoint' in lines[0] and '0.3 m travel' in lines[0], lines[0]
    result = run_graph(KP, KD, 0.12, 0.2, progress=False, params_file=str(short))
    assert result.ok                                  # within 0.13 m: runs


def test_a_rig_with_an_amplifier_gain_runs_as_flexcart_simulate_says(tmp_path):
    """A +-4 V D/A behind a gain-2 amplifier, the supply at +-5 V: the PD saturates at 5 V at the
    motor, which the D/A gives as 2.5 V. The plant took a command for D/A volts and refused every
    saturated one as beyond the +-4 V D/A (120 refusals, a 60 s stall at sample 0, exit 0),
    while the offline rig clipped it: the bag was not what `flexcart simulate --fidelity rig` gives."""
    rig = (ROOT / 'ros2_ws/src/flexcart_core/flexcart_core/config/rig.yaml').read_text()
    changed = {'dac_range:': 'dac_range: 4.0', 'amplifier_gain:': 'amplifier_gain: 2.0'}
    gain2 = tmp_path / 'gain2.yaml'
    gain2.write_text('\n'.join(next((v for k, v in changed.items() if ln.startswith(k)), ln)
                               for ln in rig.splitlines()))
    result = run_graph(40.0, 1.8, 0.02, 0.5, progress=False, params_file=str(gain2),
                       bag=tmp_path / 'bag', log_dir=tmp_path / 'logs')
    assert result.ok, f'{result.failed}: {result.message}'
    data = load_run(result.bag_path)
    sim = simulate(load_params(gain2), 40.0, 1.8, setpoint=0.02, duration=0.5, fidelity='rig')
    assert np.max(np.abs(sim.voltage)) == 5.0                         # the saturated commands matter
    assert data.state['rejected'][-1] == 0
    assert np.array_equal(data.encoder['counts'], sim.counts)
    assert np.array_equal(data.state['position'], sim.position)


def test_a_short_run_without_a_bag_reports_the_time_it_simulated():
    """The plant ran before its progress writer had matched the launcher's watcher (the watcher
    sees the writer before the writer sees it): a 0.2 s run was reported as "0.000 s simulated"
    in about 1 of 3 runs (8 runs pass by luck about 4 % of the time). The plant now waits for that
    reader too."""
    for _ in range(8):
        result = run_graph(KP, KD, STEP, 0.2, progress=False)
        assert result.ok and result.sim_time == pytest.approx(0.2), (result.sim_time, result.message)


def test_an_explicit_domain_in_use_is_refused_and_a_hundred_carts_run(tmp_path):
    """Two `flexcart run` on one --domain-id drove each other's plants and recorded each other's
    samples, both exit 0. And `--carts 100`, which the README promises, failed in the plant
    (its n_carts range stopped at 20)."""
    import rclpy
    from flexcart_tools.graph.launcher import pick_domain_id
    domain = pick_domain_id()
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node('someone_elses_node', context=ctx)
    try:
        env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
        proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'run', '--kp', '20', '--kd', '1', '--duration', '0.1',
                               '--carts', '100', '--domain-id', str(domain)],
                              capture_output=True, text=True, timeout=120, env=env)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith('flexcart:')]
    assert proc.returncode == 2 and lines == [ln for ln in proc.stderr.splitlines() if ln.strip()], proc.stderr
    assert f'--domain-id {domain} is in use' in lines[0], lines
    result = run_graph(KP, KD, STEP, 0.1, progress=False, n_carts=100, bag=tmp_path / 'bag')
    assert result.ok, f'{result.failed}: {result.message}'
    assert load_run(result.bag_path).encoder['counts'].shape == (101, 100)


@pytest.mark.parametrize('node,item,option', [
    ('plant', 'duration:=0.5', '--duration'), ('plant', 'rate:=2000.0', '--plant-rate'),
    ('plant', 'wait_subscribers:=0', 'from the readers it starts'), ('controller', 'mode:=realtime', '--mode'),
    ('controller', 'kp:=50.0', '--kp'), ('controller', 'plant_rate:=2000.0', '--plant-rate')])
def test_a_node_argument_the_run_sets_itself_is_refused_naming_the_option_that_sets_it(node, item, option):
    # Each reached one node alone, exit 0: a 0.5 s plant in a 0.2 s run, a 2 kHz plant under a
    # controller dividing 1 kHz, a realtime controller answering a lockstep plant (12 s of wall).
    with pytest.raises(FlexcartError, match=f'^--{node}-arg {item.split(":=")[0]}: the run sets it itself.*{option}'):
        run_graph(KP, KD, STEP, 0.2, progress=False, **{f'{node}_args': [item]})


def test_a_controller_argument_without_a_value_is_refused_naming_its_option():
    # It said "--plant-arg expects name:=value" for a --controller-arg.
    with pytest.raises(FlexcartError, match="^--controller-arg expects name:=value, got 'tau'$"):
        run_graph(KP, KD, STEP, 0.2, progress=False, controller_args=['tau'])


def test_flexcart_run_at_other_rates_runs_both_nodes_and_describes_the_bag_at_them(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'run', '--kp', '20', '--kd', '1', '--duration', '0.2',
                           '--plant-rate', '2000', '--controller-rate', '250', '--bag', str(tmp_path / 'run')],
                          capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    d = load_run(tmp_path / 'run')
    # 0.2 s: samples 0..400 of a 2 kHz plant, a command for every 8th (D = 2000 / 250)
    assert d.samples['/encoder'] == 401 and d.samples['/motor_command'] == 51, d.samples
    assert d.meta_float('plant_rate') == 2000.0 and d.meta_float('controller_rate') == 250.0
    proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'run', '--kp', '20', '--kd', '1', '--duration', '0.2',
                           '--plant-rate', '1000', '--controller-rate', '300'], capture_output=True, text=True,
                          timeout=120, env=env)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines()[-1] == (
        'flexcart: error: --plant-rate must be a whole multiple of --controller-rate, got 1000 and 300 Hz')


def test_a_node_that_exits_is_reported_with_its_last_error_line_even_after_much_output(tmp_path):
    """The launcher's report of a node that ended: its exit status and its last error line.

    Issue 17: `flexcart run` reported "recorder: recorder: matched /clock" for a recorder whose
    log went on to "recorder: closed ...": the launcher read the log the moment it saw the exit,
    before its pump thread had written the last lines the process printed. Here the "recorder"
    (a stand-in via node_wrappers) prints 50,000 lines and then its error and exits 3 at once."""
    script = 'yes "recorder: busy" | head -n 50000; echo "recorder: error: the disk is on fire"; exit 3'
    result = run_graph(KP, KD, STEP, 1.0, mode='lockstep', bag=tmp_path / 'run', progress=False,
                       log_dir=tmp_path / 'logs', node_wrappers={'recorder': ['sh', '-c', script, 'sh']})
    assert not result.ok and result.failed == 'recorder'
    assert result.message.startswith('exited with status 3: recorder: error: the disk is on fire'), result.message
