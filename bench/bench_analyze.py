"""Benchmark: recording cost per message and `flexcart analyze` of a 10-minute 1 kHz bag, MCAP beside sqlite3.

Builds the messages of a synthetic run: 1 kHz encoder, plant_state and /clock, 500 Hz
motor_command, a first-order 1 cm step on the passive cart, from one serialized template per
type with the fields patched in numpy (2 million serialize_cdr calls would take minutes). Each
storage's bag is written through the recorder's own BagWriter in timestamp order with a flush
every 0.2 s of bag time, in batches of 20 ms (as the recorder does): the write time per message is the recording
cost. Then load_run + analyze_run, median of --repeat runs, MCAP against sqlite3 (the baseline,
measured in the same run). Target: analyze of the MCAP bag under 3 s.

    python bench/bench_analyze.py [--minutes 10] [--repeat 3] [--keep DIR]
"""
import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))

from flexcart_tools import bags  # noqa: E402
from flexcart_tools.analysis import analyze_run  # noqa: E402
from flexcart_recorder.bag import BagWriter  # noqa: E402
from flexcart_recorder.msgdefs import typestore  # noqa: E402


def _put(mat, off, values, dtype):
    width = np.dtype(dtype).itemsize
    vals = np.ascontiguousarray(np.asarray(values, dtype=dtype).reshape(len(mat), -1))
    mat[:, 4 + off:4 + off + vals.shape[1] * width] = vals.view(np.uint8)


def _stamps(mat, t_ns):
    _put(mat, 0, t_ns // 10**9, '<i4')
    _put(mat, 4, t_ns % 10**9, '<u4')


def build_messages(minutes: float):
    ts = typestore()
    n = int(minutes * 60 * 1000) + 1
    k = np.arange(n, dtype=np.int64)
    t = k * 1e-3
    t_ns = k * 10**6
    y = 0.01 * (1 - np.exp(-t / 0.3))
    E, C, S, K = (ts.types[x] for x in (bags.ENCODER, bags.COMMAND, bags.STATE, bags.CLOCK))
    Time = ts.types['builtin_interfaces/msg/Time']
    Header = ts.types['std_msgs/msg/Header']
    h = Header(stamp=Time(sec=0, nanosec=0), frame_id='')
    enc_t = ts.serialize_cdr(E(header=h, sample=0, counts=np.zeros(2, np.int32)), bags.ENCODER)
    st_t = ts.serialize_cdr(S(header=h, sample=0, position=np.zeros(2), velocity=np.zeros(2), current=0.0,
                              voltage=0.0, power=0.0, commanded_voltage=0.0,
                              at_end_stop=np.zeros(2, bool), command_timed_out=False, rejected_commands=0,
                              foreign_commands=0, implausible_commands=0, command_sample=-1,
                              command_age=float('nan')),
                            bags.STATE)
    cmd_t = ts.serialize_cdr(C(header=h, voltage=0.0, sample=0), bags.COMMAND)
    clk_t = ts.serialize_cdr(K(clock=Time(sec=0, nanosec=0)), bags.CLOCK)

    lay = bags.encoder_layout(enc_t)
    enc = np.tile(np.frombuffer(enc_t, np.uint8), (n, 1))
    _stamps(enc, t_ns)
    _put(enc, lay['sample'], k, '<u8')
    counts = np.stack([np.floor(y / 2.275e-5 + 0.5)] * 2, axis=1)
    _put(enc, lay['counts'], counts, '<i4')

    lay = bags.state_layout(st_t)
    st = np.tile(np.frombuffer(st_t, np.uint8), (n, 1))
    _stamps(st, t_ns)
    _put(st, lay['sample'], k, '<u8')
    _put(st, lay['position'], np.stack([y, y], axis=1), '<f8')
    _put(st, lay['velocity'], np.stack([np.gradient(y, t)] * 2, axis=1), '<f8')
    volts = 2.0 * np.exp(-t / 0.05)
    _put(st, lay['voltage'], volts, '<f8')
    _put(st, lay['current'], volts / 2.6, '<f8')
    _put(st, lay['power'], volts * volts / 2.6, '<f8')

    kc = k[::2]
    lay = bags.command_layout(cmd_t)
    cmd = np.tile(np.frombuffer(cmd_t, np.uint8), (kc.size, 1))
    _stamps(cmd, kc * 10**6)
    _put(cmd, lay['sample'], kc, '<u8')
    _put(cmd, lay['voltage'], 2.0 * np.exp(-kc * 1e-3 / 0.05), '<f8')

    clk = np.tile(np.frombuffer(clk_t, np.uint8), (n, 1))
    _stamps(clk, t_ns)

    topics = [('/clock', bags.CLOCK, clk, t_ns), ('/plant_state', bags.STATE, st, t_ns),
              ('/encoder', bags.ENCODER, enc, t_ns), ('/motor_command', bags.COMMAND, cmd, kc * 10**6)]
    return topics


def write_bag(path: Path, topics, storage: str) -> tuple[int, float]:
    """The messages through the recorder's BagWriter in stamp order; (count, s of writing)."""
    custom = {'setpoint': '0.01', 'plant_rate': '1000.0', 'duration': str(float(topics[0][3][-1]) * 1e-9),
              'encoder_resolution': '2.275e-05'}
    stamps = np.concatenate([s for _, _, _, s in topics])
    which = np.concatenate([np.full(len(s), i) for i, (_, _, _, s) in enumerate(topics)])
    rows = np.concatenate([np.arange(len(s)) for _, _, _, s in topics])
    order = np.lexsort((which, stamps))
    raws = [[m.tobytes() for m in mat] for _, _, mat, _ in topics]
    flush_every = 200_000_000      # ns of bag time: 0.2 s, as the recorder
    t0 = time.perf_counter()
    w = BagWriter(path, custom, storage)
    handles = [w.topic(name, mt, {}) for name, mt, _, _ in topics]
    next_flush = flush_every
    st, wh, rw = stamps[order].tolist(), which[order].tolist(), rows[order].tolist()
    batch_ns = 20_000_000          # the recorder writes what one 20 ms poll released, as one batch
    batch, batch_end = [], batch_ns
    for s_ns, i, r in zip(st, wh, rw):
        if s_ns >= batch_end:
            w.write_many(batch)
            batch, batch_end = [], batch_end + batch_ns
        if s_ns >= next_flush:
            w.write_many(batch)
            batch = []
            w.flush()
            next_flush += flush_every
        batch.append((handles[i], s_ns, raws[i][r]))
    w.write_many(batch)
    w.close()
    return len(st), time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--minutes', type=float, default=10.0)
    ap.add_argument('--repeat', type=int, default=3, help='analyze runs per storage (median; default 3)')
    ap.add_argument('--keep', metavar='DIR', help='write the bags here and keep them')
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix='flexcart-bench-analyze-'))
    root = Path(args.keep) if args.keep else tmp
    root.mkdir(parents=True, exist_ok=True)
    topics = build_messages(args.minutes)
    results = {}
    for storage in ('sqlite3', 'mcap'):
        bag = root / f'bag_{storage}'
        count, t_write = write_bag(bag, topics, storage)
        size = sum(f.stat().st_size for f in bag.iterdir())
        times = []
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            data = bags.load_run(bag)
            summary = analyze_run(data, 0.01)
            times.append(time.perf_counter() - t0)
        results[storage] = (count, t_write, size, float(np.median(times)), times, data, summary)
        print(f'{storage:8s} {args.minutes:g} min, {count} messages, {size / 1e6:.0f} MB: recording '
              f'{t_write / count * 1e6:.2f} us/message ({t_write:.1f} s); load_run + analyze_run median '
              f'{np.median(times):.2f} s of {", ".join(f"{t:.2f}" for t in times)}; encoder samples '
              f'{data.encoder["sample"].size}, Ts {summary["stepinfo"]["SettlingTime"]:.3f} s')
    base, new = results['sqlite3'], results['mcap']
    print(f'mcap / sqlite3: recording cost {new[1] / base[1]:.2f}x, analyze {new[3] / base[3]:.2f}x; '
          f'analyze of the MCAP bag {new[3]:.2f} s (target < 3 s: {"met" if new[3] < 3 else "MISSED"})')
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
