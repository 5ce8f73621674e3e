"""The benchmarks' own measuring parts run on today's code (a bench that breaks is found by the
suite, not on the next speed run). No timing is asserted: benchmarks check speed, tests do not."""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = '''
import sys
sys.path.insert(0, "bench")
import bench_graph
costs = bench_graph.plant_side_costs(20)
print(sorted(costs))
print(all(v > 0 for v in costs.values()), bench_graph.compute_cost(20) > 0)
'''


def test_bench_graph_measures_the_plant_side_costs_and_the_pure_compute():
    # The plant's own methods for a sample's messages, a rig step, the two publishes; then the
    # core alone (2 rig steps + a PD update), as bench_graph.py runs them before the graph.
    out = subprocess.run([sys.executable, '-c', PROBE], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.strip().splitlines()
    assert lines[-2] == str(sorted(['rig step', 'build messages',
                                    'publish encoder + plant_state, no subscriber']))
    assert lines[-1] == 'True True'


CEILING_PROBE = '''
import sys
sys.path.insert(0, "bench")
import bench_graph as b
b.PATTERN_RUNS[(False, True)][:] = [2e-4, 1e-4, 4e-4]      # s per tick: 10x, 20x, 5x
b.PATTERN_RUNS[(True, True)][:] = [5e-5, 5e-5, 5e-5]       # 40x
b.FLOOR_RUNS[("events", 2, "udp")][:] = [1e-4, 0.8e-4, 2e-4]
b.FLOOR_RUNS[("events", 1, "udp")][:] = [2e-5, 2e-5, 2e-5]
floors = {("events", 2, "udp"): 1e-4, ("events", 1, "udp"): 2e-5}   # no pinned floor: left out
for line in b.pattern_ceiling(floors):
    print(line)
'''


def test_bench_graph_prints_the_pattern_floors_as_a_share_of_the_floors_the_targets_name():
    # Hand-worked: a recorded separate pattern of 0.2 ms a tick (10x) against a 0.1 ms two-process
    # round trip (20x) is 0.50; round by round 0.1/0.2, 0.08/0.1, 0.2/0.4. Composed: 40x over 100x.
    out = subprocess.run([sys.executable, '-c', CEILING_PROBE], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.rstrip().splitlines()[-2:]
    assert lines[0] == ('  separate (3 processes, direct wait), with recorder: 10.00x = 0.50 of events 2p udp '
                        '(20.00x); round by round 0.50 (rounds: 0.50, 0.80, 0.50)')
    assert lines[1] == ('  composed (1 process, EventsExecutor), with recorder: 40.00x = 0.40 of events 1p udp '
                        '(100.00x); round by round 0.40 (rounds: 0.40, 0.40, 0.40)')


SHORT_RUN_PROBE = '''
import sys
from types import SimpleNamespace
sys.path.insert(0, "bench")
import bench_graph as b
# A run so short that the launcher's watcher saw its first and last progress at once (its
# plant_progress keeps only the latest): 1 sim s with no wall time between them.
b.run_graph = lambda *a, **k: SimpleNamespace(ok=True, sim_time=1.0, sim_wall_time=0.0, startup_time=0.6,
                                              shutdown_time=0.1, startup_events={}, shutdown_events={},
                                              cpu_seconds={})
print(b.lockstep_run(1.0, None, None), sorted(b.RUNS))
'''


def test_bench_graph_leaves_out_a_run_too_short_to_time_instead_of_dividing_by_zero():
    # `bench_graph.py --lockstep-seconds 1` ended in a ZeroDivisionError traceback: the run is
    # reported as not timed and left out of the medians.
    out = subprocess.run([sys.executable, '-c', SHORT_RUN_PROBE], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.rstrip().splitlines()
    assert lines[-1] == 'None []'
    assert 'too short to time' in lines[-2] and '--lockstep-seconds' in lines[-2]


VERDICT_PROBE = '''
import sys
sys.path.insert(0, "bench")
import bench_graph as b
results = {"with recorder, single executor": 8.0, "composed, with recorder, events executor": 20.0}
floors = {("events", 2, "udp"): 1.25e-4}                  # 16x real time
startup = {"a": [(0.7, 0.1), (0.9, 0.2), (2.0, 0.1)], "b": [(1.4, 0.6), (1.6, 0.6), (1.5, 0.1)]}
for line in b.target_verdicts(results, floors, startup):
    print(line)
print(b.target_verdicts({"with recorder, single executor": 4.99}, {}, {}))
'''


def test_bench_graph_says_which_of_issue_10s_targets_its_run_met():
    # Hand-worked: 8x >= 5x is met; 8x over a 16x floor is 0.50 < 0.6, not met; 20x composed is
    # exactly its target, met; the slowest start-up median is b's 1.5 s (met, <= 1.5 s), the
    # slowest shutdown median b's 0.6 s (not met). A floor that was not measured leaves its line out.
    out = subprocess.run([sys.executable, '-c', VERDICT_PROBE], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.rstrip().splitlines()
    assert lines[-6:-1] == [
        '  item 2: separate, with recorder, default nodes: 8.00x, target >= 5x: met',
        '  item 2: the same over the two-process EventsExecutor floor: 0.50, target >= 0.6: NOT met',
        '  item 3: composed, with recorder: 20.00x, target >= 20x: met',
        "  item 5: start-up, the slowest configuration's median 1.50 s, target <= 1.5 s: met",
        "  item 5: shutdown, the slowest configuration's median 0.60 s, target <= 0.5 s: NOT met"]
    assert lines[-1] == "['  item 2: separate, with recorder, default nodes: 4.99x, target >= 5x: NOT met']"


EDGE_PROBE = '''
import sys
sys.path.insert(0, "bench")
import bench_graph as b
results = {"with recorder, single executor": 9.55, "composed, with recorder, events executor": 19.999}
for line in b.target_verdicts(results, {("events", 2, "udp"): 1.25e-4}, {"a": [(1.503, 0.2)]}):
    print(line)
'''


def test_a_verdict_line_never_rounds_its_figure_across_the_target():
    # bench run of 2026-12-25 04:01 printed "0.60, target >= 0.6: NOT met" for a median of ~0.597.
    # Hand-worked: 9.55x over a 16x floor is 0.596875; 19.999x composed; a 1.503 s start-up.
    out = subprocess.run([sys.executable, '-c', EDGE_PROBE], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.rstrip().splitlines() == [
        '  item 2: separate, with recorder, default nodes: 9.55x, target >= 5x: met',
        '  item 2: the same over the two-process EventsExecutor floor: 0.597, target >= 0.6: NOT met',
        '  item 3: composed, with recorder: 19.999x, target >= 20x: NOT met',
        "  item 5: start-up, the slowest configuration's median 1.503 s, target <= 1.5 s: NOT met",
        "  item 5: shutdown, the slowest configuration's median 0.20 s, target <= 0.5 s: met"]


BESIDE_PROBE = '''
import sys
sys.path.insert(0, "bench")
import bench_graph as b
label = "with recorder, single executor"
# (floor s per round trip before, speed, floor s per round trip after)
b.BESIDE_RUNS[label] = [(1.25e-4, 8.0, 1.0e-4), (2e-4, 7.0, 2e-4), (1e-4, 13.0, 1e-4)]
print(", ".join(f"{r:.4f}" for r in b.beside_ratios(label)))
for line in b.target_verdicts({label: 8.0}, {("events", 2, "udp"): 1.25e-4}, {}):
    print(line)
'''


def test_bench_graph_also_judges_item_2_over_the_floor_measured_beside_each_run():
    # Hand-worked: floors of 16x and 20x around an 8x run average 18x, so 8 / 18 = 0.4444; 7 / 10 =
    # 0.7000; 13 / 20 = 0.6500. Their median 0.65 meets 0.6, where the same run over the rounds'
    # 16x floor (0.50) does not: both lines are printed, the round-based one first.
    out = subprocess.run([sys.executable, '-c', BESIDE_PROBE], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.rstrip().splitlines()
    assert lines == [
        '0.4444, 0.7000, 0.6500',
        '  item 2: separate, with recorder, default nodes: 8.00x, target >= 5x: met',
        '  item 2: the same over the two-process EventsExecutor floor: 0.50, target >= 0.6: NOT met',
        '  item 2: the same over the two-process EventsExecutor floor, over the floor measured beside each run: '
        '0.65, target >= 0.6: met']


ANALYZE_PROBE = '''
import sys, tempfile
from pathlib import Path
import numpy as np
sys.path.insert(0, "bench")
import bench_analyze
from flexcart_tools.bags import load_run
topics = bench_analyze.build_messages(0.005)
with tempfile.TemporaryDirectory() as d:
    count, _ = bench_analyze.write_bag(Path(d) / "bag", topics, "mcap")
    run = load_run(Path(d) / "bag")
    print(count, sorted(run.samples.items()))
    k = np.array([0, 100, 300])
    print(np.max(np.abs(run.state["position"][k, 1] - 0.01 * (1 - np.exp(-k * 1e-3 / 0.3)))))
'''


def test_bench_analyze_builds_the_synthetic_run_it_times():
    # 0.005 min of the synthetic run: samples 0..300 at 1 kHz of encoder, plant_state and /clock,
    # 151 commands at 500 Hz; the passive cart on 0.01 (1 - exp(-t / 0.3)) m (its docstring). The
    # bench had broken when PlantState gained its command fields, unnoticed: no test ran it.
    out = subprocess.run([sys.executable, '-c', ANALYZE_PROBE], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    counts, error = out.stdout.strip().splitlines()[-2:]
    assert counts == ("1054 [('/clock', 301), ('/encoder', 301), ('/motor_command', 151), "
                      "('/plant_state', 301)]")
    assert float(error) < 1e-15


def test_bench_transport_refuses_a_realtime_run_too_short_to_have_ages():
    # The first 2 s are left out of the ages: a 2 s run ended in numpy's IndexError after its runs.
    out = subprocess.run([sys.executable, 'bench/bench_transport.py', '--realtime-seconds', '2'], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.strip().splitlines()[-1] == (
        'bench_transport.py: error: --realtime-seconds must be over 2 (the ages are taken after the first 2 s), '
        'or 0 to skip the realtime runs'), out.stderr[-2000:]
