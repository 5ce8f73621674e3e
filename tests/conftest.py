"""Test isolation: every test process keeps DDS on loopback, on a domain of its own, with
ROS logs in a temporary folder. Set before anything imports rclpy.

Every temporary file of the run, the suite's and its children's (each `flexcart run` keeps its
node logs in a folder of its own, ~250 of them a suite run), goes into one folder, removed when
the suite passes and kept, its path printed, when it does not."""
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUITE_TMP = tempfile.mkdtemp(prefix='flexcart-tests-')
os.environ['TMPDIR'] = tempfile.tempdir = SUITE_TMP
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))
os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='flexcart-test-roslog-'))
for p in (ROOT / 'tools', ROOT / 'ros2_ws' / 'src' / 'flexcart_plant', ROOT / 'ros2_ws' / 'src' / 'flexcart_controller'):
    if str(p) not in sys.path:
        sys.path.append(str(p))


@pytest.fixture
def ros_context():
    """An rclpy Context of the test's own (on the domain above), shut down after the test."""
    import rclpy      # here, not at the top: the environment above is set first
    context = rclpy.context.Context()
    rclpy.init(context=context)
    yield context
    rclpy.shutdown(context=context)


def pytest_sessionfinish(session, exitstatus):
    if exitstatus == 0:
        shutil.rmtree(SUITE_TMP, ignore_errors=True)
    else:
        print(f"\nthe run's temporary files (node logs, bags) are kept in {SUITE_TMP}", file=sys.stderr)
