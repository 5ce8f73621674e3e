"""Discovery as the project's Fast DDS profile sets it up (rosenv.fastdds_profiles).

A node's participant announces itself ANNOUNCEMENTS times ANNOUNCEMENT_PERIOD_NS apart, then
every 3 s. Fast DDS's default spacing (100 ms) covered only the first 0.4 s of a participant's
life, and a node made later than that (the plant, the slowest to import, on a loaded machine)
matched the others only at their next periodic announcement: 3 s late. The test listens on the
loopback port of another participant of the domain (the initial peers of
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) and looks at the announcements one node sends there.
"""
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from flexcart_tools.graph import rosenv
from flexcart_tools.graph.launcher import pick_domain_id

# RTPS well-known ports (DDSI-RTPS 9.6.1.1): PB + DG * domain + d1 + PG * participant id.
PB, DG, PG, D1 = 7400, 250, 2, 10
LISTEN_FOR_S = 2.5          # after the first announcement: all initial ones, not yet the periodic (3 s)

NODE = """
import time, rclpy
from rclpy.node import Node
rclpy.init()
node = Node('announcer')
print('up', flush=True)
time.sleep(4.0)
node.destroy_node()
rclpy.shutdown()
"""


def _announcements(domain: int) -> list[float]:
    """Arrival times (s) of the RTPS datagrams one node sends to participant 1's port."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(('127.0.0.1', PB + DG * domain + D1 + PG * 1))   # the node itself takes id 0
    sock.settimeout(0.2)
    with tempfile.TemporaryDirectory(prefix='flexcart-discovery-') as d:
        profiles = rosenv.fastdds_profiles_file(Path(d))
        env = rosenv.child_environment(ROS_DOMAIN_ID=str(domain), ROS_LOG_DIR=d,
                                       FASTRTPS_DEFAULT_PROFILES_FILE=str(profiles),
                                       FASTDDS_DEFAULT_PROFILES_FILE=str(profiles))
        proc = subprocess.Popen([sys.executable, '-c', NODE], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        arrivals = []
        try:
            end = time.monotonic() + 30.0
            while time.monotonic() < end and (not arrivals or time.monotonic() - arrivals[0] < LISTEN_FOR_S):
                try:
                    data, _ = sock.recvfrom(65536)
                except socket.timeout:
                    if proc.poll() is not None:
                        break
                    continue
                if data[:4] == b'RTPS':
                    arrivals.append(time.monotonic())
        finally:
            sock.close()
            out, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err[-2000:]
        assert 'XMLPARSER' not in err, err[-2000:]       # the profile was taken as it is
    return arrivals


def test_a_node_spreads_its_initial_announcements_over_the_profiles_period():
    arrivals = _announcements(pick_domain_id())
    # One announcement when the participant is enabled, then the initial ones.
    assert len(arrivals) == 1 + rosenv.ANNOUNCEMENTS, arrivals
    gaps = [b - a for a, b in zip(arrivals, arrivals[1:])]
    # Fast DDS's defaults would give 0.1 s gaps (0.5 s in all); a loaded machine makes gaps
    # longer, not shorter.
    period = rosenv.ANNOUNCEMENT_PERIOD_NS * 1e-9
    assert statistics.median(gaps) >= 0.75 * period, gaps
    assert arrivals[-1] - arrivals[0] >= 0.75 * rosenv.ANNOUNCEMENTS * period, gaps
