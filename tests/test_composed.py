"""`flexcart run --composed` (issue 10 item 3): plant, controller and recorder as nodes of one
process and one executor, still talking over their topics.

The expectations are independent of the composed code: the separate-process run of the same
settings (launcher.run_graph without composed, three processes over UDP) and the offline rig
(`flexcart simulate --fidelity rig`, flexcart_core.simulate, no ROS at all). The bags are read
twice: by flexcart_tools.bags.load_run (the project's decoder) and by mcap-ros2-support (Foxglove's
decoder, from the schemas in the files).
"""
import math
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from flexcart_core.errors import FlexcartError
from flexcart_core.params import load_params
from flexcart_core.simulate import simulate
from flexcart_tools.bags import load_run
from flexcart_tools.graph.launcher import run_graph

from interrupt import ctrl_c_when

ROOT = Path(__file__).resolve().parents[1]
KP, KD, STEP = 40.0, 1.8, 0.01
DURATION = 3.0
RIG_TOPICS = ('/encoder', '/motor_command', '/plant_state', '/clock')
# Legitimately different between two runs of the same settings, whatever the process layout:
# - header.frame_id of encoder and motor_command: the nodes' source tokens,
#   '<node>#<pid>-<random>' (a controller follows one plant, the plant obeys one source);
# - /diagnostics: each node reports every second of *wall* time (so their number and their
#   counters' moments depend on the machine), and its final report at its end;
# - custom_data.out_of_stamp_order: how many messages the recorder took later than HOLD after
#   messages with later stamps (an arrival-order fact; in practice the controller's diagnostics);
# - re-published samples: a controller-tick sample unanswered for 0.5 s wall is published again
#   (and answered again) on a loaded machine; both decoders' comparisons keep the first copy.
# Everything else is compared: every field of every message of encoder, motor_command,
# plant_state and /clock, their header stamps and bag times, the topics' message counts, and
# the rest of the custom data.
VARYING_CUSTOM = {'out_of_stamp_order'}


def _env():
    return {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp('composed')
    separate = run_graph(KP, KD, STEP, DURATION, bag=d / 'separate', progress=False)
    assert separate.ok, f'{separate.failed}: {separate.message}'
    composed = run_graph(KP, KD, STEP, DURATION, bag=d / 'composed', progress=False, composed=True)
    assert composed.ok, f'{composed.failed}: {composed.message}'
    return separate, composed


def test_a_composed_run_reports_as_a_separate_one(runs):
    separate, composed = runs
    assert composed.returncodes == {'composed': 0}
    assert composed.sim_time == separate.sim_time == DURATION
    assert 0 < composed.sim_wall_time <= composed.wall_time
    assert {'plant: in the graph', 'controller: in the graph', 'recorder: in the graph',
            'recorder: matched /motor_command', 'watcher: following the plant', 'plant: first sample'} \
        <= set(composed.startup_events)
    log = (composed.log_dir / 'composed.log').read_text()
    assert 'plant up' in log and 'PD up' in log and 'recorder: closed' in log
    assert 'progress' not in log          # the events go to the launcher's pipe, not the log


def test_composed_bag_equals_the_separate_process_bag_field_for_field(runs):
    a, b = load_run(runs[0].bag_path), load_run(runs[1].bag_path)
    assert a.complete and b.complete and a.problems == [] and b.problems == []
    assert {k: v for k, v in a.meta.items() if k not in VARYING_CUSTOM} == \
        {k: v for k, v in b.meta.items() if k not in VARYING_CUSTOM}
    n = int(DURATION * 1000) + 1
    assert b.samples['/plant_state'] == a.samples['/plant_state'] == n
    assert b.samples['/clock'] == a.samples['/clock'] == n // 2 + 1
    for part in ('encoder', 'state', 'command'):
        pa, pb = getattr(a, part), getattr(b, part)
        assert set(pa) == set(pb)
        for key in pa:
            if isinstance(pa[key], np.ndarray):
                assert pa[key].dtype == pb[key].dtype and pa[key].shape == pb[key].shape, (part, key)
                assert pa[key].tobytes() == pb[key].tobytes(), f'{part}.{key} differs'
    assert np.array_equal(b.encoder['sample'], np.arange(n))
    assert np.array_equal(b.command['sample'], np.arange(0, n, 2))


def _offered_qos(bag: Path) -> dict:
    """topic -> the offered QoS profiles of its writers, as the bag's metadata.yaml lists them."""
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return {t['topic_metadata']['name']: t['topic_metadata']['offered_qos_profiles']
            for t in meta['topics_with_message_count']}


def test_every_topic_of_the_composed_bag_has_its_writers_qos_as_in_the_separate_bag(runs):
    # A topic's QoS is looked up at its first message. /diagnostics' first messages are the
    # nodes' final reports: the composed process took them only after it had destroyed the nodes,
    # so the bag said no writer offered anything (rosbag2 play then guesses the QoS).
    separate, composed = (_offered_qos(r.bag_path) for r in runs)
    assert set(composed) == set(separate) >= set(RIG_TOPICS) | {'/diagnostics'}
    for topic, profiles in composed.items():
        assert profiles, f'{topic}: no offered QoS recorded'
        fields = ('reliability', 'durability', 'history')
        assert {tuple(p[f] for f in fields) for p in profiles} == \
            {tuple(p[f] for f in fields) for p in separate[topic]}, topic


def _decode(bag: Path) -> dict:
    """topic -> [(bag time, message as a dict without header.frame_id, frame_id)] in file order,
    decoded by mcap-ros2-support from the file's own schemas; a re-published sample's second copy
    (and its second answer) dropped."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    out, seen = {}, set()
    with open(next(bag.glob('*.mcap')), 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=list(RIG_TOPICS),
                                                                         log_time_order=False):
            fields = _as_dict(decoded)
            frame_id = fields.get('header', {}).pop('frame_id', None)
            key = (channel.topic, fields.get('sample', fields.get('clock')))
            if channel.topic in ('/encoder', '/motor_command'):
                if key in seen:
                    continue
                seen.add(key)
            out.setdefault(channel.topic, []).append((message.log_time, fields, frame_id))
    # In stamp order: a message the recorder took late (a starved moment) sits later in the file.
    return {topic: sorted(msgs, key=lambda m: m[0]) for topic, msgs in out.items()}


def _as_dict(msg):
    if hasattr(msg, '__slots__'):
        return {name: _as_dict(getattr(msg, name)) for name in msg.__slots__}
    if isinstance(msg, (list, tuple)):
        return [_as_dict(x) for x in msg]
    if isinstance(msg, float) and math.isnan(msg):
        return 'nan'                       # NaN == NaN for the comparison (command_age at sample 0)
    return msg


def test_composed_bag_equals_the_separate_bag_message_for_message_by_an_independent_decoder(runs):
    a, b = _decode(runs[0].bag_path), _decode(runs[1].bag_path)
    assert set(a) == set(b) == set(RIG_TOPICS)
    for topic in RIG_TOPICS:
        assert len(a[topic]) == len(b[topic]), topic
        for (ta, ma, _), (tb, mb, _) in zip(a[topic], b[topic]):
            assert ta == tb and ma == mb, (topic, ta, ma, tb, mb)
            stamp = mb['header']['stamp'] if 'header' in mb else mb['clock']
            assert tb == stamp['sec'] * 10**9 + stamp['nanosec']          # bag time = header stamp
    # The source tokens: one plant, one controller in each run; in the composed run one process.
    tokens = {run: {t: {fid for _, _, fid in msgs[t]} for t in ('/encoder', '/motor_command')}
              for run, msgs in (('separate', a), ('composed', b))}
    for run, by_topic in tokens.items():
        assert len(by_topic['/encoder']) == len(by_topic['/motor_command']) == 1, (run, by_topic)
    pid = {run: {t: next(iter(s)).split('#')[1].split('-')[0] for t, s in by_topic.items()}
           for run, by_topic in tokens.items()}
    assert pid['composed']['/encoder'] == pid['composed']['/motor_command']
    assert pid['separate']['/encoder'] != pid['separate']['/motor_command']


def test_composed_bag_equals_the_offline_rig_sample_for_sample(runs):
    data = load_run(runs[1].bag_path)
    sim = simulate(load_params(), KP, KD, setpoint=STEP, duration=DURATION, fidelity='rig')
    assert np.array_equal(data.encoder['counts'], sim.counts)
    assert np.array_equal(data.state['position'], sim.position)
    assert np.array_equal(data.state['velocity'], sim.velocity)
    assert np.array_equal(data.state['current'], sim.current)
    assert np.array_equal(data.state['voltage'], sim.voltage)
    assert np.array_equal(data.command['voltage'], sim.command[data.command['sample']])


def _encoder_count(bag: Path) -> int:
    """Encoder messages on disk as of the recorder's last flush (its metadata.yaml), 0 before."""
    try:
        info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return 0
    return sum(t['message_count'] for t in info.get('topics_with_message_count') or ()
               if t['topic_metadata']['name'] == '/encoder')


def _as_a_terminal_job():
    # SIGINT as a shell's foreground job has it: a suite started in the background by a shell
    # (`(make test &)`) inherits SIGINT ignored, and a program started with it ignored rightly
    # keeps ignoring it (the Unix convention Python follows): the Ctrl-C below would not arrive.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_mid_run_leaves_a_complete_readable_bag(tmp_path):
    bag = tmp_path / 'interrupted'
    duration = 300.0                # far beyond the moment of the Ctrl-C at any speed
    proc = subprocess.Popen([str(ROOT / 'tools' / 'flexcart'), 'run', '--composed', '--kp', str(KP), '--kd', str(KD),
                             '--setpoint', str(STEP), '--duration', str(duration), '--bag', str(bag)],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_a_terminal_job)
    out, err = ctrl_c_when(proc, lambda: _encoder_count(bag) >= 1000)
    assert proc.returncode == 130, err
    assert 'Traceback' not in err and err.strip().splitlines()[-1] == 'flexcart: interrupted', err
    data = load_run(bag)
    n = data.encoder['sample'].size
    # The recording is complete (closed by the recorder, nothing lost); what analyze says of the
    # run itself is only that it was cut short.
    assert data.complete, data.meta
    assert all(re.fullmatch(rf'(encoder|plant_state): ends at [0-9.]+ s of the {duration:g} s run', p)
               for p in data.problems), data.problems
    assert 1000 <= n < duration * 1000
    assert np.array_equal(data.encoder['sample'], np.arange(n))
    assert np.array_equal(data.state['sample'], np.arange(data.state['sample'].size))
    assert data.state['sample'].size in (n, n - 1)   # the stop can fall between a tick's messages
    ticks = data.command['sample']
    assert np.array_equal(ticks, np.arange(0, 2 * ticks.size, 2)) and ticks[-1] <= n - 1
    # What was recorded up to the stop is the offline rig's run, sample for sample.
    m = data.state['sample'].size
    sim = simulate(load_params(), KP, KD, setpoint=STEP, duration=math.ceil(n / 1000), fidelity='rig')
    assert np.array_equal(data.encoder['counts'], sim.counts[:n])
    assert np.array_equal(data.state['position'], sim.position[:m])
    assert np.array_equal(data.command['voltage'], sim.command[ticks])


def test_ctrl_c_during_the_composed_start_up_still_closes_the_bag(tmp_path):
    """Stopped while its nodes were being created, the composed process returned without closing
    the recorder: a 58-byte MCAP file without an index, "recording: incomplete" (3 of 3 runs)."""
    from flexcart_tools.bags import read_metadata
    bag = tmp_path / 'early'
    proc = subprocess.Popen([str(ROOT / 'tools' / 'flexcart'), 'run', '--composed', '--kp', str(KP), '--kd', str(KD),
                             '--duration', '300', '--bag', str(bag)],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_a_terminal_job)
    out, err = ctrl_c_when(proc, lambda: list(bag.glob('*.mcap')))     # while its nodes are created
    assert proc.returncode == 130, err
    meta = read_metadata(bag)
    assert meta['custom_data']['recording'] == 'complete', meta


def test_composed_realtime_is_refused_in_one_line():
    proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'run', '--composed', '--mode', 'realtime',
                           '--kp', str(KP), '--kd', str(KD)], capture_output=True, text=True, timeout=120, env=_env())
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert proc.stderr.startswith('flexcart: error: --composed runs the lockstep graph only')
    with pytest.raises(FlexcartError, match='lockstep graph only'):
        run_graph(KP, KD, STEP, 1.0, mode='realtime', composed=True, progress=False)


def test_a_bad_plant_parameter_fails_naming_the_plant_and_the_parameter(tmp_path):
    result = run_graph(KP, KD, STEP, 1.0, plant_args=['masses:=[0.96, -1.0]'], bag=tmp_path / 'bag',
                       progress=False, composed=True)
    assert not result.ok and result.failed == 'plant', (result.failed, result.message)
    assert 'masses' in result.message and result.returncodes == {'composed': 2}
    proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'run', '--composed', '--kp', '20', '--kd', '1',
                           '--duration', '1', '--controller-arg', 'encoder_timeout:=-1.0'],
                          capture_output=True, text=True, timeout=120, env=_env())
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith('flexcart:')]
    assert len(lines) == 1 and 'controller failed' in lines[0] and 'encoder_timeout' in lines[0], proc.stderr
    assert 'Traceback' not in proc.stderr


def test_the_composed_driver_says_following_before_the_first_progress(ros_context):
    # The launcher's wall time of a composed run starts at "following" and sim_wall_time at the
    # first progress line; the driver looked for the plant's progress writer only every poll
    # period, so a first sample soon after the gate was reported before "following" (a fresh
    # clone's suite: sim_wall_time 0.5557 s > wall_time 0.5554 s).
    from rclpy.task import Future
    from flexcart_msgs.msg import PlantProgress
    from flexcart_tools.graph.composed_graph import _Driver
    said = []
    driver = _Driver(lambda **event: said.append(event['event']), [], Future(), None, 0.02, '',
                     context=ros_context)
    try:
        driver._on_progress(PlantProgress(sample=0, time=0.0, finished=False))
        driver._on_progress(PlantProgress(sample=2, time=0.002, finished=False))
    finally:
        driver.destroy_node()
    assert said == ['following', 'progress', 'progress']
