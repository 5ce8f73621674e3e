"""The set-up is real: custom messages import and cross a real rclpy publisher/subscriber pair,
and the node executables are installed where `ros2 run` looks for them."""
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
INSTALL = ROOT / 'ros2_ws' / 'install'


def test_node_executables_are_where_ros2_run_looks():
    # Plain scripts (bin/), run by the python3 of the ROS environment: in `flexcart env` (the
    # environment the nodes need anyway, for the workspace's PYTHONPATH) that is the venv's.
    venv_python3 = shutil.which('python3', path=os.environ['PATH'])
    assert Path(venv_python3).parent == ROOT / '.venv' / 'bin'
    for pkg, exe in (('flexcart_plant', 'plant_node'), ('flexcart_controller', 'pd_controller')):
        path = INSTALL / pkg / 'lib' / pkg / exe
        assert path.is_file() and os.access(path, os.X_OK), path
        assert path.read_text().startswith('#!/usr/bin/env python3\n'), path


def test_parameters_file_is_installed_with_the_core():
    # rig.yaml is package data of flexcart_core (since the core holds the parameters): the core
    # imported from the workspace finds the source's file beside its modules.
    from flexcart_core import params
    assert Path(params.__file__).is_relative_to(ROOT / 'ros2_ws')
    assert not Path(params.__file__).is_relative_to(ROOT / 'ros2_ws' / 'src')
    source = ROOT / 'ros2_ws' / 'src' / 'flexcart_core' / 'flexcart_core' / 'config' / 'rig.yaml'
    assert params.default_params_path().read_text() == source.read_text()


def test_discovery_is_confined_to_loopback_in_tests():
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'


def test_flexcart_env_prints_exports_that_let_a_plain_shell_import_the_messages(tmp_path):
    exports = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'env'], capture_output=True, text=True,
                             check=True).stdout
    assert 'export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST' in exports
    script = exports + f'\nexport ROS_LOG_DIR={tmp_path}\n' + \
        'python -c "from flexcart_msgs.msg import EncoderCounts; import rclpy; print(EncoderCounts(counts=[3, -4]).counts.tolist())"'
    clean_env = {'PATH': '/usr/bin:/bin', 'HOME': os.environ.get('HOME', '/root')}
    out = subprocess.run(['bash', '-c', script], capture_output=True, text=True, env=clean_env, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '[3, -4]'


def test_custom_messages_round_trip_through_rclpy_pub_sub():
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from flexcart_msgs.msg import EncoderCounts, MotorCommand, PlantState

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        pub_node = Node('setup_test_pub', context=ctx)
        sub_node = Node('setup_test_sub', context=ctx)
        received = {'encoder': [], 'command': [], 'state': []}
        sub_node.create_subscription(EncoderCounts, 'encoder', received['encoder'].append, 10)
        sub_node.create_subscription(MotorCommand, 'motor_command', received['command'].append, 10)
        sub_node.create_subscription(PlantState, 'plant_state', received['state'].append, 10)
        enc_pub = pub_node.create_publisher(EncoderCounts, 'encoder', 10)
        cmd_pub = pub_node.create_publisher(MotorCommand, 'motor_command', 10)
        state_pub = pub_node.create_publisher(PlantState, 'plant_state', 10)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(pub_node)
        executor.add_node(sub_node)

        enc = EncoderCounts(sample=7, counts=[123456, -2**23])
        cmd = MotorCommand(voltage=-4.99755859375, sample=7)
        state = PlantState(sample=7, position=[0.01, 0.02], velocity=[-0.5, 0.25], current=0.75,
                           voltage=4.9951171875, power=3.746337890625, commanded_voltage=5.2,
                           at_end_stop=[False, True], command_timed_out=False, rejected_commands=3)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not all(received.values()):
            enc_pub.publish(enc)
            cmd_pub.publish(cmd)
            state_pub.publish(state)
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        got_enc, got_cmd, got_state = received['encoder'][0], received['command'][0], received['state'][0]
        assert got_enc.sample == 7 and list(got_enc.counts) == [123456, -2**23]
        assert got_cmd.voltage == -4.99755859375 and got_cmd.sample == 7
        assert list(got_state.position) == [0.01, 0.02] and list(got_state.velocity) == [-0.5, 0.25]
        assert got_state.power == 3.746337890625 and list(got_state.at_end_stop) == [False, True]
        assert got_state.rejected_commands == 3
        pub_node.destroy_node()
        sub_node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


def test_second_setup_run_skips_the_work_already_done():
    out = subprocess.run(['bash', str(ROOT / 'scripts' / 'setup.sh')], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert 'installing' not in out.stdout and 'colcon build' not in out.stdout, out.stdout
    assert 'ready' in out.stdout


def _pins(path):
    pins = {}
    for line in path.read_text().splitlines():
        line = line.split('#', 1)[0].strip()
        if line:
            name, _, version = line.partition('==')
            assert version, f'{path.name}: {line!r} is not pinned with =='
            pins[name.lower().replace('_', '-')] = version
    return pins


def test_every_requirement_is_pinned_and_agrees_with_the_constraints():
    reqs = _pins(ROOT / 'requirements' / 'requirements.txt')
    cons = _pins(ROOT / 'requirements' / 'constraints.txt')
    assert 'ros-jazzy-rclpy' in reqs and 'ros-jazzy-common-interfaces' in reqs
    for name, version in reqs.items():
        assert cons.get(name) == version, name


def test_the_readme_says_why_each_requirement_is_there_with_its_pinned_version():
    readme = (ROOT / 'README.md').read_text()
    section = readme.split('### Dependencies, and why each is there', 1)[1].split('\n## ', 1)[0]
    # A row's first cell names packages as `name` or a family as `prefix-*`, each followed by its
    # version; its second cell says why they are there.
    named = {}
    for line in section.splitlines():
        if line.startswith('| `'):
            cell = line.split(' | ')[0]
            waiting = []        # names before the next version ("`dask`, `distributed` 2026.11.0")
            for name, version in re.findall(r'`([^`]+)`|(?<![\w.-])([0-9]+(?:\.[0-9]+)+)', cell):
                if name:
                    waiting.append(name.lower())
                else:
                    for n in waiting:
                        named[n] = version
                    waiting = []
    for name, version in _pins(ROOT / 'requirements' / 'requirements.txt').items():
        if name in named:
            found = named[name]
        else:
            family = [p for p in named if p.endswith('-*') and name.startswith(p[:-1])]
            assert family, f'README: no row says why {name} is there'
            found = named[family[0]]
        assert found == version, f'README: {name} is pinned to {version}, the README says {found}'


def test_another_checkouts_flexcart_env_in_the_shell_is_replaced_not_mixed_in(tmp_path):
    """A shell with another checkout's `flexcart env` sourced (a user with two clones): this
    checkout's environment drops that checkout's paths and Fast DDS profile and keeps the user's
    own entries. (A fresh-clone run in such a shell used the other checkout's profile file.)"""
    from flexcart_tools.graph import rosenv
    other = tmp_path / 'other-clone'
    foreign = {
        'FLEXCART_ENV': str(other),
        'PYTHONPATH': f'{other}/ros2_ws/install/flexcart_msgs/lib/python3.11/site-packages:/opt/mine:{other}/tools',
        'AMENT_PREFIX_PATH': f'{other}/ros2_ws/install/flexcart_msgs:{other}/.venv',
        'LD_LIBRARY_PATH': f'{other}/ros2_ws/install/flexcart_msgs/lib:/opt/mine/lib',
        'PATH': f'{other}/.venv/bin:/usr/bin:/bin',
        'FASTRTPS_DEFAULT_PROFILES_FILE': f'{other}/.cache/fastdds_profiles.xml',
        'FASTDDS_DEFAULT_PROFILES_FILE': f'{other}/.cache/fastdds_profiles.xml',
    }
    env = rosenv.environment(base=foreign)
    leaked = {k: v for k, v in env.items() if str(other) in v}
    assert not leaked, leaked
    assert '/opt/mine' in env['PYTHONPATH'].split(':') and '/opt/mine/lib' in env['LD_LIBRARY_PATH'].split(':')
    assert env['PATH'].split(':')[1:] == ['/usr/bin', '/bin']
    assert env['FASTRTPS_DEFAULT_PROFILES_FILE'] == str(ROOT / '.cache' / 'fastdds_profiles.xml')
    assert env['FLEXCART_ENV'] == str(ROOT)
    # A profile of the user's own (outside any checkout) is still theirs.
    mine = dict(foreign, FASTRTPS_DEFAULT_PROFILES_FILE='/opt/mine/dds.xml', FASTDDS_DEFAULT_PROFILES_FILE='/opt/mine/dds.xml')
    assert rosenv.environment(base=mine)['FASTRTPS_DEFAULT_PROFILES_FILE'] == '/opt/mine/dds.xml'


def test_the_shell_wrapper_and_the_setup_leave_another_checkouts_env_out_too(tmp_path):
    """tools/flexcart and scripts/setup.sh source scripts/forget_other_checkout.sh before anything
    runs Python: PYTHONPATH is read before the venv's own paths, so the other checkout's tools
    would otherwise be the ones this checkout's console script imports."""
    other = tmp_path / 'other-clone'
    env = {'HOME': os.environ.get('HOME', '/root'), 'FLEXCART_ENV': str(other),
           'PYTHONPATH': f'{other}/tools:/opt/mine', 'PATH': f'{other}/.venv/bin:/usr/bin:/bin',
           'FASTRTPS_DEFAULT_PROFILES_FILE': f'{other}/.cache/fastdds_profiles.xml'}
    script = (f'ROOT={ROOT}; source {ROOT}/scripts/forget_other_checkout.sh; '
              'echo "$PYTHONPATH|$PATH|${FLEXCART_ENV-unset}|${FASTRTPS_DEFAULT_PROFILES_FILE-unset}"')
    out = subprocess.run(['/bin/bash', '-euc', script], capture_output=True, text=True, env=env, timeout=30)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '/opt/mine|/usr/bin:/bin|unset|unset'
    for path in (ROOT / 'tools' / 'flexcart', ROOT / 'scripts' / 'setup.sh'):
        assert 'source "$ROOT/scripts/forget_other_checkout.sh"' in path.read_text(), path
    # This checkout's own environment is left as it is.
    same = dict(env, FLEXCART_ENV=str(ROOT), PYTHONPATH=f'{ROOT}/tools')
    out = subprocess.run(['/bin/bash', '-euc', script], capture_output=True, text=True, env=same, timeout=30)
    assert out.stdout.strip().split('|')[0] == f'{ROOT}/tools'
