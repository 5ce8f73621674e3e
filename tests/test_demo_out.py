"""`flexcart demo --out DIR` replaces only what a demo wrote: it once removed DIR whatever it held
(`--out .` emptied the working folder), before doing any work."""
import os
import subprocess
from pathlib import Path

import pytest

from flexcart_tools.commands.demo import MARKER, fresh_output_dir
from flexcart_core.errors import FlexcartError

ROOT = Path(__file__).resolve().parents[1]


def flexcart(*args, cwd=None):
    env = {k: v for k, v in os.environ.items() if k != '_ROS_WHEELS_BOOTSTRAP_COMPLETE'}
    return subprocess.run([str(ROOT / 'tools' / 'flexcart'), *args], capture_output=True, text=True,
                          timeout=120, env=env, cwd=cwd)


@pytest.mark.parametrize('where', ['named', 'dot'])
def test_a_folder_holding_files_no_demo_wrote_is_refused_and_kept(tmp_path, where):
    mine = tmp_path / 'thesis'
    (mine / 'sub').mkdir(parents=True)
    (mine / 'thesis.txt').write_text('three years')
    (mine / 'sub' / 'data.csv').write_text('1,2\n')
    proc = flexcart('demo', '--out', '.' if where == 'dot' else str(mine), cwd=mine if where == 'dot' else None)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith('flexcart: error: --out') and 'no demo wrote' in lines[0]
    assert (mine / 'thesis.txt').read_text() == 'three years' and (mine / 'sub' / 'data.csv').exists()
    assert sorted(p.name for p in mine.iterdir()) == ['sub', 'thesis.txt']


def test_a_file_as_out_and_samples_beyond_the_design_s_limit_are_refused_in_one_line(tmp_path):
    f = tmp_path / 'notes.txt'
    f.write_text('keep')
    for args, words in ((['--out', str(f)], 'is a file'), (['--samples', '100000000', '--out', str(tmp_path / 'n')],
                                                          'between 1 and 1000000')):
        proc = flexcart('demo', *args)
        assert proc.returncode == 2 and words in proc.stderr and 'Traceback' not in proc.stderr, proc.stderr
    assert f.read_text() == 'keep' and not (tmp_path / 'n').exists()


def test_an_earlier_demo_s_output_is_replaced_and_an_empty_or_new_folder_is_used(tmp_path):
    old = tmp_path / 'demo-output'
    (old / 'bags' / 'small_step').mkdir(parents=True)
    (old / MARKER).write_text('')
    (old / 'demo.json').write_text('{}')
    fresh_output_dir(old)
    assert sorted(p.name for p in old.iterdir()) == [MARKER, 'bags'] and not any((old / 'bags').iterdir())
    empty = tmp_path / 'empty'
    empty.mkdir()
    fresh_output_dir(empty)
    fresh_output_dir(tmp_path / 'new')
    assert (tmp_path / 'new' / MARKER).exists() and (empty / MARKER).exists()
    legacy = tmp_path / 'legacy'           # a demo of before the marker: its demo.json says so
    (legacy / 'bags').mkdir(parents=True)
    (legacy / 'demo.json').write_text('{}')
    fresh_output_dir(legacy)
    assert not (legacy / 'demo.json').exists()
    with pytest.raises(FlexcartError, match='no demo wrote'):
        other = tmp_path / 'other'
        other.mkdir()
        (other / 'x').write_text('')
        fresh_output_dir(other)
