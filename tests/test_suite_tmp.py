"""The suite's temporary files stay in one folder (tests/conftest.py): removed when the suite
passes, kept and named when it fails. Before, each suite run left ~250 folders in /tmp."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

TEST = '''
import subprocess, sys, tempfile
def test_one():
    tempfile.mkdtemp(prefix="in-process-")
    subprocess.run([sys.executable, "-c", "import tempfile; tempfile.mkdtemp(prefix='child-')"], check=True)
    assert {outcome}
'''


@pytest.mark.parametrize('outcome', [True, False])
def test_a_suite_leaves_its_temporary_files_only_when_it_fails(tmp_path, outcome):
    suite, tmp = tmp_path / 'suite', tmp_path / 'tmp'
    suite.mkdir()
    tmp.mkdir()
    shutil.copy(ROOT / 'tests' / 'conftest.py', suite / 'conftest.py')
    (suite / 'test_probe.py').write_text(TEST.format(outcome=outcome))
    env = dict(os.environ, TMPDIR=str(tmp))
    env.pop('ROS_LOG_DIR', None)
    out = subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider', str(suite)], cwd=suite,
                         capture_output=True, text=True, timeout=120, env=env)
    left = list(tmp.iterdir())
    if outcome:
        assert out.returncode == 0 and left == [], (out.stdout[-1000:], left)
    else:
        assert out.returncode == 1, out.stdout[-1000:]
        assert len(left) == 1 and left[0].name.startswith('flexcart-tests-'), left
        kept = {p.name.split('-')[0] for p in left[0].iterdir()}
        assert {'in', 'child', 'flexcart'} <= kept, kept     # the test's, its child's, the ROS logs
        assert f"the run's temporary files (node logs, bags) are kept in {left[0]}" in out.stderr
