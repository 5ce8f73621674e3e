"""Benchmark: `flexcart analyze` of a 10-minute 1 kHz recorder bag (target: under 5 s).

Writes a synthetic bag with rosbags (sqlite3, like the recorder): 1 kHz encoder, plant_state and
/clock, 500 Hz motor_command, a first-order 1 cm step on the passive cart. Messages are built
from one serialized template per type with the fields patched in numpy (writing 2 million
messages through serialize_cdr would take minutes). Then times load_run + analyze_run.

    python bench/bench_analyze.py [--minutes 10] [--keep DIR]
"""
import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))

from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402

from flexcart_tools import bags  # noqa: E402
from flexcart_tools.cmd_analyze import analyze_run  # noqa: E402
from flexcart_tools.recorder import typestore  # noqa: E402


def _put(mat, off, values, dtype):
    width = np.dtype(dtype).itemsize
    vals = np.ascontiguousarray(np.asarray(values, dtype=dtype).reshape(len(mat), -1))
    mat[:, 4 + off:4 + off + vals.shape[1] * width] = vals.view(np.uint8)


def _stamps(mat, t_ns):
    _put(mat, 0, t_ns // 10**9, '<i4')
    _put(mat, 4, t_ns % 10**9, '<u4')


def write_bag(path: Path, minutes: float) -> int:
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
                              at_end_stop=np.zeros(2, bool), command_timed_out=False, rejected_commands=0),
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

    with Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        for key, value in {'setpoint': '0.01', 'plant_rate': '1000.0', 'duration': str(minutes * 60),
                           'encoder_resolution': '2.275e-05', 'recording': 'complete'}.items():
            w.set_custom_data(key, value)
        conns = [(w.add_connection(topic, mt, typestore=ts), mat, stamps) for topic, mt, mat, stamps in (
            ('/clock', bags.CLOCK, clk, t_ns), ('/plant_state', bags.STATE, st, t_ns),
            ('/encoder', bags.ENCODER, enc, t_ns), ('/motor_command', bags.COMMAND, cmd, kc * 10**6))]
        for conn, mat, stamps in conns:
            for i in range(len(mat)):
                w.write(conn, int(stamps[i]), mat[i].tobytes())
    return 3 * n + kc.size


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--minutes', type=float, default=10.0)
    ap.add_argument('--keep', metavar='DIR', help='write the bag here and keep it')
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix='flexcart-bench-analyze-'))
    bag = Path(args.keep) if args.keep else tmp / 'bag'
    t0 = time.perf_counter()
    count = write_bag(bag, args.minutes)
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    data = bags.load_run(bag)
    t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    summary = analyze_run(data, 0.01)
    t_analyze = time.perf_counter() - t0
    total = t_load + t_analyze
    print(f'bag: {args.minutes:g} min, {count} messages, {sum(f.stat().st_size for f in bag.iterdir()) / 1e6:.0f} MB '
          f'(written in {t_write:.1f} s)')
    print(f'load_run {t_load:.2f} s + analyze_run {t_analyze:.2f} s = {total:.2f} s  '
          f'(target < 5 s: {"met" if total < 5 else "MISSED"})')
    print(f'check: encoder samples {data.encoder["sample"].size}, Ts {summary["stepinfo"]["SettlingTime"]:.3f} s')
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
