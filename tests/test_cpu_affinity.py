"""CPU affinity of the node processes (`cpu_affinity`, the recorder's `--cpu-affinity`,
`flexcart run --pin-cpus`). What the threads got is asked of the kernel (sched_getaffinity of
every thread in /proc/PID/task), not of the nodes; the CPU lists and the placement are checked
against lists written out by hand."""
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from flexcart_core.errors import FlexcartError
from flexcart_runtime.realtime import cpu_list, parse_cpu_list
from flexcart_tools.bags import load_run
from flexcart_tools.graph.launcher import PLANT_EXE, run_graph
from flexcart_tools.graph.node_args import pinned_placement

from test_composed import ROOT, _env as _cli_env
from test_faults import _start, _stop
from test_realtime_deadlines import Lines, _threads

KP, KD, STEP = 20.0, 1.0, 0.01
ALLOWED = sorted(os.sched_getaffinity(0))


@pytest.mark.parametrize('text, cpus', [('1', (1,)), ('0,2', (0, 2)), ('2-3', (2, 3)), ('0,2-4', (0, 2, 3, 4)),
                                        (' 3 , 1', (1, 3)), ('1,1', (1,))])
def test_cpu_lists_are_read_as_the_kernel_writes_them(text, cpus):
    assert parse_cpu_list(text) == cpus


@pytest.mark.parametrize('text', ['', 'x', '1-', '3-1', '-1', '1;2', '0x1'])
def test_a_bad_cpu_list_is_refused_naming_it(text):
    with pytest.raises(ValueError, match='not a CPU list'):
        parse_cpu_list(text)


def test_cpu_lists_are_written_as_the_kernel_writes_them():
    assert cpu_list((0,)) == '0'
    assert cpu_list((4, 0, 2, 3)) == '0,2-4'
    assert cpu_list(range(8)) == '0-7'


def test_pin_cpus_puts_the_plant_alone_on_the_first_cpu():
    assert pinned_placement({0, 1}) == {'plant': (0,), 'controller': (1,), 'recorder': (1,)}
    assert pinned_placement({7, 2, 5}) == {'plant': (2,), 'controller': (5,), 'recorder': (5, 7)}
    assert pinned_placement({3}) is None


def _affinities(pid) -> dict:
    out = {}
    for tid in _threads(pid):
        try:
            out[tid] = frozenset(os.sched_getaffinity(tid))
        except ProcessLookupError:    # ended meanwhile
            continue
    return out


def test_a_node_with_cpu_affinity_runs_every_thread_on_that_cpu():
    cpu = ALLOWED[-1]
    plant = _start(PLANT_EXE, 'mode:=lockstep', 'wait_subscribers:=0', f'cpu_affinity:=[{cpu}]')
    out = Lines(plant)
    try:
        assert out.wait_for(f'pinned to CPU {cpu} (every thread)'), out.text()
        assert out.wait_for('plant up'), out.text()
        time.sleep(0.3)     # the middleware's threads made after the pinning inherit it
        got = _affinities(plant.pid)
        assert len(got) >= 3 and set(got.values()) == {frozenset({cpu})}, got
    finally:
        _stop(plant)
    assert plant.returncode == 0, out.text()


def test_a_cpu_the_process_may_not_use_is_a_warning_and_the_node_runs_on_every_cpu():
    plant = _start(PLANT_EXE, 'mode:=lockstep', 'wait_subscribers:=0', 'cpu_affinity:=[4000]')
    out = Lines(plant)
    try:
        assert out.wait_for('plant up'), out.text()
        time.sleep(0.3)
        assert set(_affinities(plant.pid).values()) == {frozenset(ALLOWED)}
    finally:
        _stop(plant)
    warnings = [x for x in out.text().splitlines() if 'cpu_affinity 4000 not possible' in x]
    assert len(warnings) == 1 and 'running on' in warnings[0], out.text()
    assert 'pinned to CPU' not in out.text()


def test_a_negative_cpu_is_refused_at_start_up_in_one_line():
    plant = _start(PLANT_EXE, 'mode:=lockstep', 'cpu_affinity:=[-1]')
    text = _stop_after_exit(plant)
    assert plant.returncode not in (0, None), text
    assert 'parameter cpu_affinity: CPU numbers are 0..8191, got [-1]' in text
    assert 'Traceback' not in text


def _stop_after_exit(proc) -> str:
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        pass
    return _stop(proc)


def test_pinned_run_places_each_node_and_records_the_same_bag_as_an_unpinned_one(tmp_path):
    runs = {}
    for pinned in (False, True):
        result = run_graph(KP, KD, STEP, 1.0, bag=tmp_path / str(pinned), progress=False, pin_cpus=pinned)
        assert result.ok, f'{result.failed}: {result.message}'
        runs[pinned] = load_run(result.bag_path)
        logs = {n: (result.log_dir / f'{n}.log').read_text() for n in ('plant', 'controller', 'recorder')}
        if pinned and len(ALLOWED) >= 2:
            assert f'pinned to CPU {ALLOWED[0]} (every thread)' in logs['plant']
            assert f'pinned to CPU {ALLOWED[1]} (every thread)' in logs['controller']
            assert f'recorder: pinned to CPU {cpu_list(ALLOWED[1:])}' in logs['recorder']
        else:
            assert not any('pinned to CPU' in text for text in logs.values()), logs
    a, b = runs[False], runs[True]
    assert a.problems == [] and b.problems == []
    for part in ('encoder', 'state', 'command'):
        pa, pb = getattr(a, part), getattr(b, part)
        for key in pa:
            if isinstance(pa[key], np.ndarray):
                assert pa[key].tobytes() == pb[key].tobytes(), f'{part}.{key} differs'


def test_pin_cpus_with_composed_is_refused_in_one_line():
    proc = subprocess.run([str(ROOT / 'tools' / 'flexcart'), 'run', '--composed', '--pin-cpus',
                           '--kp', str(KP), '--kd', str(KD)], capture_output=True, text=True, timeout=120,
                          env=_cli_env())
    assert proc.returncode == 2
    assert proc.stderr.strip() == 'flexcart: error: --pin-cpus places separate processes; --composed runs one'
    with pytest.raises(FlexcartError, match='--composed runs one'):
        run_graph(KP, KD, STEP, 1.0, composed=True, pin_cpus=True, progress=False)


def test_the_recorder_refuses_a_bad_cpu_list_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, '-m', 'flexcart_recorder.recorder', '--bag', str(tmp_path / 'bag'),
                           '--cpu-affinity', '3-1'], capture_output=True, text=True, timeout=60, env=_cli_env())
    assert proc.returncode == 2
    assert proc.stderr.strip() == "recorder: error: not a CPU list: '3-1' (3-1 runs backwards)"
    assert not (tmp_path / 'bag').exists()
