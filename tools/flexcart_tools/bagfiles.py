"""A bag directory (rosbag2, MCAP or sqlite3, earlier flexcart versions too) as files: what it
holds (`bag_info`), its topics as tables for MATLAB/pandas (`export`), its MCAP index rewritten
after a crash (`recover`). bags.load_run reads the messages."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from flexcart_core.errors import FlexcartError

from .bags import load_run, read_metadata, read_only_sqlite

FORMATS = ('csv', 'mat', 'parquet')


def _bag_dir(bag) -> Path:
    path = Path(bag)
    if not path.exists():
        raise FlexcartError(f'bag {path} does not exist')
    if not path.is_dir():
        raise FlexcartError(f'{path} is not a rosbag2 bag directory')
    return path


def _qos_list(value) -> list:
    """Offered QoS profiles from metadata (a list) or a serialized YAML string (channel metadata, old bags)."""
    import yaml
    if isinstance(value, str):
        try:
            value = yaml.safe_load(value) if value.strip() else []
        except yaml.YAMLError:
            return []
    return list(value) if isinstance(value, list) else []


def bag_info(bag) -> dict:
    """A dict of what the bag holds, counted from its file (not only from metadata.yaml)."""
    path = _bag_dir(bag)
    meta = read_metadata(path)
    qos_meta = {t['topic_metadata']['name']: _qos_list(t['topic_metadata'].get('offered_qos_profiles'))
                for t in meta.get('topics_with_message_count') or [] if 'topic_metadata' in t}
    mcaps, dbs = sorted(path.glob('*.mcap')), sorted(path.glob('*.db3'))
    topics = []
    problems = []
    if mcaps:
        from .mcapio import McapFormatError, scan
        storage, files = 'mcap', mcaps
        start = end = None
        for f in mcaps:
            try:
                s = scan(f)
            except (McapFormatError, OSError, ValueError) as exc:
                raise FlexcartError(f'bag {path} cannot be read: {exc}') from None
            if not s.complete:
                problems.append(f'{f.name} has no index (recorder killed or failed): complete chunks read; '
                                f'`flexcart bag recover {path}` writes it')
            for cid, ch in sorted(s.channels.items()):
                times = s.log_times(cid)
                if times.size:
                    start = int(times.min()) if start is None else min(start, int(times.min()))
                    end = int(times.max()) if end is None else max(end, int(times.max()))
                schema = s.schemas.get(ch.schema_id)
                qos = _qos_list(ch.metadata.get('offered_qos_profiles', ''))
                topics.append({'name': ch.topic, 'type': schema.name if schema else '', 'count': int(times.size),
                               'serialization_format': ch.message_encoding,
                               'type_hash': ch.metadata.get('topic_type_hash', ''),
                               'offered_qos_profiles': qos_meta.get(ch.topic) or qos})
    elif dbs:
        import sqlite3
        storage, files = 'sqlite3', dbs
        start = end = None
        for f in dbs:
            try:
                con = read_only_sqlite(f)
                cols = [r[1] for r in con.execute('PRAGMA table_info(topics)')]
                qcol = 'offered_qos_profiles' if 'offered_qos_profiles' in cols else "''"
                hcol = 'type_description_hash' if 'type_description_hash' in cols else "''"
                rows = con.execute(f'SELECT id, name, type, serialization_format, {qcol}, {hcol} FROM topics').fetchall()
                stats = dict((tid, (n, lo, hi)) for tid, n, lo, hi in con.execute(
                    'SELECT topic_id, COUNT(*), MIN(timestamp), MAX(timestamp) FROM messages GROUP BY topic_id'))
                con.close()
            except sqlite3.Error as exc:
                raise FlexcartError(f'bag {path} is truncated or corrupt: {exc}') from None
            for tid, name, typ, fmt, qos, digest in rows:
                n, lo, hi = stats.get(tid, (0, None, None))
                if lo is not None:
                    start = lo if start is None else min(start, lo)
                    end = hi if end is None else max(end, hi)
                topics.append({'name': name, 'type': typ, 'count': int(n), 'serialization_format': fmt,
                               'type_hash': digest or '', 'offered_qos_profiles': qos_meta.get(name) or _qos_list(qos)})
    else:
        raise FlexcartError(f'bag {path} has no .mcap or .db3 file')
    custom = {str(k): str(v) for k, v in (meta.get('custom_data') or {}).items()}
    if custom.get('recording') != 'complete':
        problems.append('not closed by the recorder (recording: ' + custom.get('recording', 'not recorded') + ')')
    return {'path': str(path), 'storage': storage, 'files': [f.name for f in files],
            'size_bytes': int(sum(f.stat().st_size for f in files)),
            'ros_distro': meta.get('ros_distro', ''),
            'start_ns': start, 'end_ns': end,
            'duration_s': (end - start) * 1e-9 if start is not None else 0.0,
            'message_count': int(sum(t['count'] for t in topics)), 'topics': topics,
            'custom_data': custom, 'complete': custom.get('recording') == 'complete', 'problems': problems}


def topic_tables(data, resolution: float) -> dict:
    """{topic: {column: 1-D array}} of a RunData, SI units in the column names (cart i = index i)."""
    tables = {}
    if data.encoder is not None:
        e = data.encoder
        t = {'t_s': e['t'], 'stamp_ns': e['stamp'], 'sample': e['sample']}
        for i in range(e['counts'].shape[1]):
            t[f'counts_cart{i}'] = e['counts'][:, i]
            t[f'position_cart{i}_m'] = e['counts'][:, i] * resolution
        tables['encoder'] = t
    if data.state is not None:
        s = data.state
        t = {'t_s': s['t'], 'stamp_ns': s['stamp'], 'sample': s['sample']}
        for i in range(s['position'].shape[1]):
            t[f'position_cart{i}_m'] = s['position'][:, i]
        for i in range(s['velocity'].shape[1]):
            t[f'velocity_cart{i}_m_per_s'] = s['velocity'][:, i]
        t.update({'current_A': s['current'], 'voltage_V': s['voltage'], 'power_W': s['power'],
                  'commanded_voltage_V': s['commanded_voltage']})
        for i in range(s['at_end_stop'].shape[1]):
            t[f'at_end_stop_cart{i}'] = s['at_end_stop'][:, i]
        t.update({'command_timed_out': s['timed_out'], 'rejected_commands': s['rejected']})
        tables['plant_state'] = t
    if data.command is not None:
        c = data.command
        tables['motor_command'] = {'t_s': c['t'], 'stamp_ns': c['stamp'], 'sample': c['sample'],
                                   'voltage_V': c['voltage'], 'source_applied': c['applied']}
    return tables


def export(bag, fmt: str, out=None) -> list[Path]:
    if fmt not in FORMATS:
        raise FlexcartError(f'format must be one of {", ".join(FORMATS)}, got {fmt!r}')
    data = load_run(bag, need=())
    res = data.meta_float('encoder_resolution', 2.275e-5)
    tables = topic_tables(data, res)
    if not tables:
        raise FlexcartError(f'bag {bag} has no flexcart topics to export')
    path = Path(bag).resolve()          # `bag export .`: the folder's own name, not ''
    out = Path(out) if out else path.parent / f'{path.name}-export'
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:              # a file there, or no permission
        raise FlexcartError(f'cannot write the export to {out}: {exc.strerror}') from None
    written = []
    if fmt == 'csv':
        for topic, cols in tables.items():
            f = out / f'{topic}.csv'
            names = list(cols)
            arrs = [np.asarray(cols[n]) for n in names]
            with open(f, 'w') as fh:
                fh.write(','.join(names) + '\n')
                fmts = ['%.9f' if n == 't_s' else ('%d' if a.dtype.kind in 'iub' else '%.17g')
                        for n, a in zip(names, arrs)]
                # One record per row, each column its own type: a 2-D array would be float64
                # throughout, and a stamp of 1.8e18 ns is not a float64 (rounded by up to 128 ns).
                table = np.rec.fromarrays([a.astype(np.float64) if a.dtype.kind == 'f' else a.astype(np.int64)
                                           for a in arrs]) if arrs else None
                if table is not None and table.size:
                    np.savetxt(fh, table, delimiter=',', fmt=fmts)
            written.append(f)
    elif fmt == 'mat':
        import scipy.io
        f = out / f'{path.name}.mat'
        content = {topic: {n: np.asarray(a, dtype=np.float64 if np.asarray(a).dtype.kind == 'f' else
                                         (np.uint8 if np.asarray(a).dtype.kind == 'b' else np.int64)).reshape(-1, 1)
                           for n, a in cols.items()} for topic, cols in tables.items()}
        content['custom_data'] = {k: str(v) for k, v in data.meta.items() if k.isidentifier()}
        scipy.io.savemat(f, content, do_compression=True)
        written.append(f)
    else:
        import pyarrow as pa
        import pyarrow.parquet as pq
        meta = {k.encode(): str(v).encode() for k, v in data.meta.items()}
        for topic, cols in tables.items():
            f = out / f'{topic}.parquet'
            table = pa.table({n: np.asarray(a) for n, a in cols.items()}).replace_schema_metadata(meta)
            pq.write_table(table, f)
            written.append(f)
    return written


def recover(bag) -> dict:
    """Rewrite a cut-short MCAP file with an index; metadata.yaml with the true counts. Returns counts."""
    import os

    import yaml
    from mcap.writer import CompressionType, Writer

    from .mcapio import McapFormatError, scan
    path = _bag_dir(bag)
    mcaps = sorted(path.glob('*.mcap'))
    if not mcaps:
        if sorted(path.glob('*.db3')):
            raise FlexcartError(f'bag {path} is sqlite3: it needs no recovery (a killed recorder leaves its '
                                f'last commit readable)')
        raise FlexcartError(f'bag {path} has no .mcap file')
    if len(mcaps) > 1:
        raise FlexcartError(f'bag {path} has {len(mcaps)} MCAP files (split bags are not supported)')
    src = mcaps[0]
    try:
        s = scan(src)
    except (McapFormatError, OSError, ValueError) as exc:
        raise FlexcartError(f'bag {path} cannot be read: {exc}') from None
    counts = {ch.topic: s.count(cid) for cid, ch in s.channels.items()}
    if s.complete:
        return {'recovered': False, 'counts': counts}
    meta = read_metadata(path)
    msgs = []
    for cid in s.channels:
        times = s.log_times(cid)
        for t, raw in zip(times.tolist(), s.messages(cid)):
            msgs.append((t, cid, raw))
    msgs.sort(key=lambda m: (m[0], m[1]))
    tmp = src.with_name(src.name + '.recovering')
    with open(tmp, 'wb') as fh:
        w = Writer(fh, compression=CompressionType.NONE)
        w.start(profile=s.profile or 'ros2', library=(s.library or 'flexcart') + '; recovered by flexcart bag recover')
        schema_ids = {sid: w.register_schema(sc.name, sc.encoding, sc.data) for sid, sc in s.schemas.items()}
        chan_ids = {cid: w.register_channel(ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0),
                                            dict(ch.metadata)) for cid, ch in s.channels.items()}
        for t, cid, raw in msgs:
            w.add_message(chan_ids[cid], log_time=t, data=raw, publish_time=t)
        start = msgs[0][0] if msgs else 0
        duration = (msgs[-1][0] - start) if msgs else 0
        if meta:
            meta['message_count'] = len(msgs)
            meta['starting_time'] = {'nanoseconds_since_epoch': start}
            meta['duration'] = {'nanoseconds': duration}
            for t in meta.get('topics_with_message_count') or []:
                t['message_count'] = counts.get(t['topic_metadata']['name'], 0)
            for f in meta.get('files') or []:
                f.update({'message_count': len(msgs), 'starting_time': {'nanoseconds_since_epoch': start},
                          'duration': {'nanoseconds': duration}})
            cd = meta.setdefault('custom_data', {}) or {}
            meta['custom_data'] = cd
            if cd.get('recording') == 'complete':
                cd['recording'] = 'incomplete'
            cd['recovered'] = 'index rewritten by flexcart bag recover'
            w.add_metadata('rosbag2', {'serialized_metadata': yaml.safe_dump(meta, sort_keys=False)})
        w.finish()
    # The file as it was stays beside the recovered one (not *.mcap: readers take the recovered).
    kept = src.with_name(src.name + '.cut')
    os.replace(src, kept)
    os.replace(tmp, src)
    if meta:
        text = yaml.safe_dump({'rosbag2_bagfile_information': meta}, sort_keys=False, default_flow_style=False)
        mtmp = path / '.metadata.yaml.tmp'
        mtmp.write_text(text)
        mtmp.replace(path / 'metadata.yaml')
    return {'recovered': True, 'counts': counts, 'messages': len(msgs), 'salvaged': s.salvaged,
            'dropped_bytes': int(s.size - max(s.data_end, s.salvaged_end)), 'kept': kept.name,
            'metadata': bool(meta)}
