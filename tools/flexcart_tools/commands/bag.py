"""`flexcart bag info|export|recover BAG`: what a bag holds, its tables for MATLAB/pandas, its index after a crash.

Works on MCAP bags (the default) and sqlite3 bags, including those of earlier flexcart versions.
"""
from __future__ import annotations

import datetime

from ..bagfiles import FORMATS, bag_info, export, recover


def register(subparsers) -> None:
    p = subparsers.add_parser('bag', help='bag info, export (csv/mat/parquet) and recover',
                              description='Inspect, export or repair a rosbag2 bag recorded by flexcart '
                                          '(MCAP or sqlite3).')
    sub = p.add_subparsers(dest='bag_command', metavar='ACTION')
    i = sub.add_parser('info', help='what `ros2 bag info` prints, plus the run description',
                       description='Storage, duration, start/end, messages per topic with types and offered QoS, '
                                   'size, and the custom data of the run (gains, setpoint, mode, rig, completeness).')
    i.add_argument('bag', help='bag directory')
    i.add_argument('--json', action='store_true', help='print one JSON object')
    i.set_defaults(func=run_info)
    e = sub.add_parser('export', help='one table per topic (SI units in the column names)',
                       description='Write one table per topic: csv (a file per topic), mat (one MATLAB file, a '
                                   'struct per topic; `load` opens it) or parquet (a file per topic).')
    e.add_argument('bag', help='bag directory')
    e.add_argument('--format', choices=FORMATS, required=True)
    e.add_argument('--out', metavar='DIR', help='output directory (default: BAG-export next to the bag)')
    e.set_defaults(func=run_export)
    r = sub.add_parser('recover', help='write the index of an MCAP file cut short (recorder killed)',
                       description='Rewrite an MCAP file whose recorder was killed or failed (no summary) with its '
                                   'complete chunks, index and summary, and metadata.yaml with the true counts.')
    r.add_argument('bag', help='bag directory')
    r.set_defaults(func=run_recover)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


# ------------------------------------------------------------------------------------------ info

def _fmt_time(ns) -> str:
    if ns is None:
        return '-'
    dt = datetime.datetime.fromtimestamp(ns // 10**9, tz=datetime.timezone.utc)
    return f'{dt:%b %d %Y %H:%M:%S}.{ns % 10**9:09d} UTC ({ns // 10**9}.{ns % 10**9:09d})'   # exact, not a float


def _fmt_duration(info) -> str:
    if info['start_ns'] is None:
        return '0.000000000s'
    ns = info['end_ns'] - info['start_ns']
    return f'{ns // 10**9}.{ns % 10**9:09d}s'


def _fmt_size(n: int) -> str:
    for unit in ('B', 'KiB', 'MiB', 'GiB'):
        if n < 1024 or unit == 'GiB':
            return f'{n:.1f} {unit}' if unit != 'B' else f'{n} B'
        n /= 1024
    return f'{n} B'


def _fmt_qos(q: dict) -> str:
    depth = f' {q.get("depth")}' if q.get('history') == 'keep_last' else ''
    return f'{q.get("reliability", "?")}/{q.get("durability", "?")}/{q.get("history", "?")}{depth}'


def run_info(args) -> int:
    from .common import print_json
    info = bag_info(args.bag)
    if args.json:
        print_json(info)
        return 0
    lines = [('Files', ', '.join(info['files'])), ('Bag size', _fmt_size(info['size_bytes'])),
             ('Storage id', info['storage']), ('ROS Distro', info['ros_distro'] or '(not recorded)'),
             ('Duration', _fmt_duration(info)), ('Start', _fmt_time(info['start_ns'])),
             ('End', _fmt_time(info['end_ns'])), ('Messages', str(info['message_count']))]
    for k, v in lines:
        print(f'{k + ":":19s}{v}')
    print('Topic information:')
    for t in info['topics']:
        qos = ', '.join(_fmt_qos(q) for q in t['offered_qos_profiles']) or '(not recorded)'
        print(f'  Topic: {t["name"]} | Type: {t["type"]} | Count: {t["count"]} | '
              f'Serialization Format: {t["serialization_format"]}')
        print(f'    offered QoS: {qos}' + (f' | type hash: {t["type_hash"]}' if t['type_hash'] else ''))
    print('Custom data:' + ('' if info['custom_data'] else ' (none)'))
    for k, v in sorted(info['custom_data'].items()):
        print(f'  {k}: {v}')
    for p in info['problems']:
        print(f'warning: {p}')
    return 0


# ------------------------------------------------------------------------------------------ export


def run_export(args) -> int:
    for f in export(args.bag, args.format, args.out):
        print(f'wrote {f}')
    return 0


# ------------------------------------------------------------------------------------------ recover


def run_recover(args) -> int:
    r = recover(args.bag)
    if not r['recovered']:
        print(f'bag {args.bag}: the MCAP file is complete (has its index); nothing to do')
        return 0
    print(f'bag {args.bag}: index written; {r["messages"]} messages kept ('
          + ', '.join(f'{k} {v}' for k, v in r['counts'].items()) + ')'
          + (f', {r["salvaged"]} of them from a cut-off chunk' if r['salvaged'] else '')
          + f'; {r["dropped_bytes"]} bytes of a cut-off record dropped; the file as it was is kept as {r["kept"]}; '
          + ('metadata.yaml updated (recording: incomplete)' if r['metadata'] else 'no metadata.yaml to update'))
    return 0
