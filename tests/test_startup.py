"""Start-up parts of the launcher: a domain another rig uses is not picked; children start with
the ROS wheels' library path already in place (no re-exec); node processes do not load the
interface code generator."""
import os
import socket
import subprocess
import sys

from flexcart_tools.graph import launcher, rosenv


def test_a_domain_whose_participant_port_is_held_is_in_use_and_not_picked(monkeypatch):
    pairs = [d for d in range(launcher.DOMAIN_RANGE[0], launcher.DOMAIN_RANGE[1])
             if not launcher.domain_in_use(d) and not launcher.domain_in_use(d + 1)]
    assert pairs, 'no two adjacent free domains'
    taken, other = pairs[0], pairs[0] + 1
    # RTPS port mapping: 7400 + 250 * domain + 10 + 2 * participant index (metatraffic unicast).
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(('127.0.0.1', 7400 + 250 * taken + 10 + 2 * 3))   # participant index 3
        assert launcher.domain_in_use(taken)
        assert not launcher.domain_in_use(other)
        monkeypatch.setattr(launcher, 'DOMAIN_RANGE', (taken, other))
        assert {launcher.pick_domain_id() for _ in range(20)} == {other}


def test_child_environment_starts_the_venv_python_without_the_bootstrap_re_exec():
    env = rosenv.child_environment()
    assert env[rosenv.BOOTSTRAP_GUARD] == '1'
    for lib in (rosenv.VENV / rosenv.PY_SITE).glob('ros_*.libs'):
        assert str(lib.resolve()) in env['LD_LIBRARY_PATH'].split(os.pathsep)
    # rclpy's C extension loads with that path, and the interpreter did not re-exec: the
    # bootstrapper rebuilds LD_LIBRARY_PATH from a set (another order), ours arrives unchanged.
    code = ('import os, rclpy.impl.implementation_singleton as s; s.rclpy_implementation; '
            'print(os.environ["LD_LIBRARY_PATH"])')
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == env['LD_LIBRARY_PATH']


def test_a_node_process_loads_type_support_without_the_interface_code_generator(tmp_path):
    # rosidl_generator_py imports its code generator (rosidl_parser, lark, empy: ~60 ms) whenever
    # it can; node_entry marks it absent, so a node's messages load without it and still work.
    (tmp_path / 'probe_node.py').write_text(
        'import sys\n'
        'import rclpy\n'
        'from flexcart_msgs.msg import EncoderCounts\n'
        'def main(args=None):\n'
        '    rclpy.init()\n'
        '    node = rclpy.create_node("probe")\n'
        '    got = []\n'
        '    node.create_subscription(EncoderCounts, "encoder", got.append, 10)\n'
        '    pub = node.create_publisher(EncoderCounts, "encoder", 10)\n'
        '    msg = EncoderCounts(sample=7, counts=[1, -2])\n'
        '    while not got:\n'
        '        pub.publish(msg)\n'
        '        rclpy.spin_once(node, timeout_sec=0.1)\n'
        '    print(got[0].sample, list(got[0].counts), sorted(m for m in ("lark", "em", "rosidl_pycommon") if m in sys.modules))\n'
        '    node.destroy_node()\n'
        '    rclpy.shutdown()\n'
        '    return 0\n')
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path)] + sys.path))
    code = 'from flexcart_runtime.node_entry import run; run("probe_node")'
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == '7 [1, -2] []'
