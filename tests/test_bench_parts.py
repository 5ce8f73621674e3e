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
