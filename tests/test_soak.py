"""Short soak (CI version of bench/bench_soak.py): 30 s realtime at 1 kHz plant / 500 Hz controller
with the recorder, RSS of every node sampled with psutil every second.

Bounds, and why they do not flake on a loaded 2-core machine but fail if the behaviour breaks:
* Lost encoder / plant_state messages on the recorder side: exactly 0. The topics are reliable
  with 1000-deep histories and the recorder's reader is keep-all, so load only delays delivery;
  a loss means QoS or the recorder broke, not that the machine was busy.
* Plant samples at 0 V from a command timeout after the first second: at most 1 % of the
  ~29,000, and no burst longer than 250 samples (5x command_timeout). The timeout (50 ms) is
  real-time behaviour: on a shared 2-core machine a command can arrive late (measured at load
  average 5.9 with a 600 s soak running alongside: 75 samples in 5 bursts, the longest 59
  samples, ~110 ms without a fresh command while the controller's stamps kept their 2 ms grid),
  and then the plant is right to go to 0 V. Unloaded, the count is 0 (see bench/bench_soak.py).
  A controller that stops (a burst to the end), runs at a tenth of its rate (~50 % of samples)
  or a plant that ignores commands (all of them) fails.
* RSS growth of each node from its steady state (after 10 s of start-up: imports, discovery,
  the 1000-deep histories filling) to the end: < 20 MiB. Allocator arenas and the recorder's
  write cache vary by a few MiB; a per-message leak of even 250 bytes on the ~60,000 messages a
  node handles in the remaining 20 s would exceed it.
"""
import importlib.util
from pathlib import Path

import numpy as np

from flexcart_tools.bags import load_run

ROOT = Path(__file__).resolve().parents[1]
SECONDS = 30.0
MAX_TIMED_OUT_FRACTION = 0.01
MAX_TIMED_OUT_BURST = 250
MAX_RSS_GROWTH_MIB = 20.0


def _bench_soak():
    spec = importlib.util.spec_from_file_location('bench_soak', ROOT / 'bench' / 'bench_soak.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
    figures = soak.soak_figures(result.bag_path, rss, result)
    soak.print_figures(figures)
    for name in ('plant', 'controller', 'recorder'):
        memory = figures['memory_mib'][name]
        assert memory['n'] >= 10, f'{name}: too few RSS samples ({memory["n"]})'
        assert memory['growth'] < MAX_RSS_GROWTH_MIB, f'{name}: RSS grew {memory["growth"]:.1f} MiB'
