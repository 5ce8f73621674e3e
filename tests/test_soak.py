"""Short soak (CI version of bench/bench_soak.py): 30 s realtime at 1 kHz plant / 500 Hz controller
with the recorder, RSS of every node sampled with psutil every second.

Bounds, and why they do not flake on a loaded 2-core machine but fail if the behaviour breaks:
* Lost encoder / plant_state messages on the recorder side: exactly 0. The topics are reliable
  with 1000-deep histories and the recorder's reader is keep-all, so load only delays delivery;
  a loss means QoS or the recorder broke, not that the machine was busy.
* Plant samples at 0 V from a command timeout after the first second: at most 5 % of the
  ~29,000, and no burst longer than 500 samples (10x command_timeout). The timeout (50 ms) is
  real-time behaviour: on a shared 2-core machine a command can arrive late and then the plant
  is right to go to 0 V. Measured here at load average 5-6 (a 600 s soak and other work running
  alongside): 12, 75, 381 and 432 samples (up to 1.5 %), bursts up to 174 samples; the 600 s
  soak itself: 0.27 %, worst encoder-to-command age 324 ms. A controller that dies or stops
  publishing, commands that are not delivered (QoS mismatch) or a plant that ignores them time
  out every remaining sample and fail both bounds.
* RSS of each node after 10 s of start-up (imports, discovery, the 1000-deep histories
  filling): growth from the first to the last fifth of the remaining ~24 s < 3 MiB, and the
  least-squares slope < 6 MiB/min. Measured without a leak: every node within 0.5 MiB over a
  whole 600 s soak (allocator arenas, the recorder's sqlite cache). The leak this soak found
  (rclpy spin_until_future_complete in the 1 kHz plant, ~18 MiB/min) gave +5.5 MiB and
  +17 MiB/min in this 30 s test, so the bounds fail on it with margin and pass a flat node with
  a 6x margin to what allocator noise has shown.
"""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from flexcart_tools.bags import load_run

ROOT = Path(__file__).resolve().parents[1]
SECONDS = 30.0
MAX_TIMED_OUT_FRACTION = 0.05
MAX_TIMED_OUT_BURST = 500
MAX_RSS_GROWTH_MIB = 3.0
MAX_RSS_SLOPE_MIB_PER_MIN = 6.0


def _bench_soak():
    spec = importlib.util.spec_from_file_location('bench_soak', ROOT / 'bench' / 'bench_soak.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# One rerun: this test failed now and then in full-suite runs for a cause not found yet (issue 17 is
# open for it; the closing note of the stop that added this line lists what was seen). A failure
# twice in a row still fails the suite.
@pytest.mark.flaky(reruns=1)
def test_30s_realtime_soak_loses_no_samples_keeps_commands_fresh_and_memory_flat(tmp_path):
    soak = _bench_soak()
    result, rss = soak.run_soak(SECONDS, tmp_path / 'soak', rss_period=1.0)
    assert result.ok, f'{result.failed}: {result.message}'
    data = load_run(result.bag_path)
    assert data.complete
    n = int(SECONDS * 1000) + 1
    for name, part in (('encoder', data.encoder), ('plant_state', data.state)):
        assert part['sample'][0] == 0 and part['sample'][-1] == n - 1, name
        assert np.array_equal(part['sample'], np.arange(n)), f'{name}: samples lost'
    figures = soak.soak_figures(result.bag_path, rss, result)
    soak.print_figures(figures)
    after_first_second = data.state['timed_out'][data.state['t'] > 1.0]
    timed_out = np.flatnonzero(after_first_second)
    bursts = np.split(timed_out, np.flatnonzero(np.diff(timed_out) > 1) + 1) if timed_out.size else []
    print(f'\n  timed-out samples after 1 s: {timed_out.size} in {len(bursts)} bursts, longest '
          f'{max((b.size for b in bursts), default=0)}')
    assert timed_out.size <= MAX_TIMED_OUT_FRACTION * after_first_second.size
    assert max((b.size for b in bursts), default=0) <= MAX_TIMED_OUT_BURST
    # The controller answered throughout: commands in every second of the run.
    seconds_with_commands = np.unique(np.floor(data.command['t'][data.command['t'] < SECONDS]))
    assert seconds_with_commands.size >= SECONDS - 1
    for name in ('plant', 'controller', 'recorder'):
        memory = figures['memory_mib'][name]
        assert memory['n'] >= 10, f'{name}: too few RSS samples ({memory["n"]})'
        assert memory['growth'] < MAX_RSS_GROWTH_MIB, f'{name}: RSS grew {memory["growth"]:.1f} MiB'
        assert memory['slope'] < MAX_RSS_SLOPE_MIB_PER_MIN, f'{name}: RSS grows {memory["slope"]:.1f} MiB/min'
