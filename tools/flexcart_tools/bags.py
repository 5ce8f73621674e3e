"""Recorded runs: a recorder bag (rosbag2: MCAP read with mcapio, sqlite3 with rosbags) as numpy arrays.

Speed: a 10-minute 1 kHz bag holds ~2 million messages; deserializing them one by one in
Python takes tens of seconds. Every message of a topic has the same CDR layout (same frame_id
length, same number of carts), so the raw messages are joined into one (n, size) byte array and
each field is read at its offset with a numpy view. Offsets follow ROS 2 CDR (XCDR1): after the
4-byte encapsulation header, every primitive is aligned to its size (8-byte types to 8),
sequences are a uint32 length then the elements. /clock is counted, not decoded.

Errors (missing, empty, unreadable or truncated bags, missing topics) are BagError, a
FlexcartError: one line, non-zero exit. A bag cut short (recorder killed, run not finished) is
loaded as far as it goes and the gaps are listed in RunData.problems.
"""
from __future__ import annotations

import math
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flexcart_core.errors import FlexcartError

ENCODER = 'flexcart_msgs/msg/EncoderCounts'
COMMAND = 'flexcart_msgs/msg/MotorCommand'
STATE = 'flexcart_msgs/msg/PlantState'
CLOCK = 'rosgraph_msgs/msg/Clock'
DIAGNOSTICS = 'diagnostic_msgs/msg/DiagnosticArray'
NEEDED = {ENCODER: 'encoder', STATE: 'plant_state', COMMAND: 'motor_command'}


class BagError(FlexcartError):
    """The bag is missing, unreadable, empty or lacks what the analysis needs."""


@dataclass
class RunData:
    """A recorded run. Times in s from the first sample (header stamps), SI units.

    encoder: t, sample (T,), counts (T, N) int64; state: t, sample, position/velocity (T, N),
    current, voltage, power, commanded_voltage, timed_out, rejected, foreign, implausible,
    command_sample, command_age (T,), at_end_stop (T, N);
    command: t, sample, voltage, source (index into sources, the frame_ids), applied (the plant
    applied commands of that source: applied_sources) (C,), every source's. Sorted by stamp;
    in lockstep one per sample and source (re-published samples dropped).
    diagnostics: the nodes' DiagnosticStatus messages in bag order, each a dict t (s), name,
    level, message, values ({key: text}); empty for bags recorded before the nodes had them.
    """
    path: Path
    meta: dict
    samples: dict                     # topic -> messages in the bag
    encoder: dict
    state: dict
    command: dict
    complete: bool                    # the recorder closed the bag
    problems: list = field(default_factory=list)
    diagnostics: list = field(default_factory=list)

    def meta_float(self, key: str, default=None):
        try:
            return float(self.meta[key])
        except (KeyError, TypeError, ValueError):
            return default


# ------------------------------------------------------------------------------------- CDR layout

def _align(offset: int, n: int) -> int:
    return (offset + n - 1) // n * n


def _header_end(raw: bytes) -> int:
    """Offset (in the payload, after the 4-byte encapsulation) just past std_msgs/Header."""
    strlen = int.from_bytes(raw[4 + 8:4 + 12], 'little')
    return 12 + strlen


def encoder_layout(raw: bytes) -> dict:
    o = _header_end(raw)
    sample = _align(o, 8)
    n_off = _align(sample + 8, 4)
    n = int.from_bytes(raw[4 + n_off:4 + n_off + 4], 'little')
    return {'sample': sample, 'counts': n_off + 4, 'n': n, 'size': 4 + n_off + 4 + 4 * n}


def command_layout(raw: bytes) -> dict:
    o = _header_end(raw)
    voltage = _align(o, 8)
    sample = voltage + 8
    return {'voltage': voltage, 'sample': sample, 'size': 4 + sample + 8}


def state_layout(raw: bytes) -> dict:
    def u32(off):
        return int.from_bytes(raw[4 + off:4 + off + 4], 'little')
    o = _header_end(raw)
    lay = {'sample': _align(o, 8)}
    o = lay['sample'] + 8
    for name in ('position', 'velocity'):
        o = _align(o, 4)
        n = u32(o)
        o += 4
        if n:
            o = _align(o, 8)
        lay[name], lay['n'] = o, n
        o += 8 * n
    o = _align(o, 8)
    for name in ('current', 'voltage', 'power', 'commanded_voltage'):
        lay[name] = o
        o += 8
    o = _align(o, 4)
    nb = u32(o)
    lay['at_end_stop'], lay['nb'] = o + 4, nb
    o += 4 + nb
    lay['command_timed_out'] = o
    o += 1
    o = _align(o, 4)
    lay['rejected_commands'] = o
    o += 4
    # Safety fields (issue 13): foreign/implausible counts, applied command sample and age.
    lay['foreign_commands'], lay['implausible_commands'] = o, o + 4
    o = _align(o + 8, 8)
    lay['command_sample'], lay['command_age'] = o, o + 8
    lay['size'] = 4 + o + 16
    return lay


def _matrix(raws, size: int) -> np.ndarray:
    if isinstance(raws, np.ndarray):
        return raws
    return np.frombuffer(b''.join(raws), dtype=np.uint8).reshape(len(raws), size)


def _field(mat: np.ndarray, payload_offset: int, dtype: str, count: int = 1) -> np.ndarray:
    width = np.dtype(dtype).itemsize * count
    start = 4 + payload_offset
    out = np.ascontiguousarray(mat[:, start:start + width]).view(dtype)
    return out if count > 1 else out[:, 0]


def _stamps(mat: np.ndarray) -> np.ndarray:
    return _field(mat, 0, '<i4').astype(np.int64) * 1_000_000_000 + _field(mat, 4, '<u4').astype(np.int64)


def _by_layout(raws, layout_fn) -> tuple[list[bytes], dict, int]:
    """The raw messages that share the first message's layout (every one, for a recorder bag).

    raws: a list of bytes, or an (n, size) uint8 matrix of messages of one size (MCAP reader).
    """
    if isinstance(raws, np.ndarray):
        lay = layout_fn(raws[0].tobytes())
        if raws.shape[1] == lay['size']:
            return raws, lay, 0
        raws = [r.tobytes() for r in raws]
    lay = layout_fn(raws[0])
    same = [r for r in raws if len(r) == lay['size']]
    return same, lay, len(raws) - len(same)


def _dedup(sample: np.ndarray) -> np.ndarray:
    """Indices sorting by sample with repeats (re-published samples) dropped, first kept."""
    _, first = np.unique(sample, return_index=True)
    return first


def decode_encoder(raws: list[bytes], *, in_order: bool = False) -> dict:
    """Columns of EncoderCounts messages: by sample with repeats dropped, or with in_order
    as they came (repeats kept: a live reader's batch, which may span a plant's restart)."""
    raws, lay, odd = _by_layout(raws, encoder_layout)
    m = _matrix(raws, lay['size'])
    sample = _field(m, lay['sample'], '<u8').astype(np.int64)
    counts = _field(m, lay['counts'], '<i4', lay['n']).reshape(len(raws), lay['n']).astype(np.int64)
    idx = slice(None) if in_order else _dedup(sample)
    return {'stamp': _stamps(m)[idx], 'sample': sample[idx], 'counts': counts[idx], 'odd': odd}


def decode_command(raws: list[bytes]) -> dict:
    """Columns of MotorCommand messages by stamp, of every source: 'source' indexes 'sources'
    (the frame_ids, in the order first seen). Sources whose frame_ids differ in length have
    messages of other sizes, so each size is decoded with its own layout."""
    if isinstance(raws, np.ndarray):
        groups = [raws]
    else:
        by_size: dict[int, list] = {}
        for r in raws:
            by_size.setdefault(len(r), []).append(r)
        groups = list(by_size.values())
    names: dict[str, int] = {}
    cols: dict[str, list] = {'stamp': [], 'sample': [], 'voltage': [], 'source': []}
    odd = 0
    for group in groups:
        lay = command_layout(bytes(group[0]))
        if len(group[0]) != lay['size']:
            odd += len(group)
            continue
        m = _matrix(group, lay['size'])
        cols['stamp'].append(_stamps(m))
        cols['sample'].append(_field(m, lay['sample'], '<u8').astype(np.int64))
        cols['voltage'].append(_field(m, lay['voltage'], '<f8'))
        cols['source'].append(_sources(m, lay['voltage'], names))
    if not cols['stamp']:
        raise ValueError('no MotorCommand message has the MotorCommand layout')
    out = {k: np.concatenate(v) for k, v in cols.items()}
    order = np.argsort(out['stamp'], kind='stable')   # realtime commands repeat samples: keep them all
    out = {k: v[order] for k, v in out.items()}
    # Sources numbered in the order their first commands are stamped
    seen, first = np.unique(out['source'], return_index=True)
    in_order = seen[np.argsort(first)]
    renumber = np.empty(len(names), dtype=np.int64)
    renumber[in_order] = np.arange(in_order.size)
    out['source'] = renumber[out['source']]
    by_index = list(names)
    out['sources'] = [by_index[i] for i in in_order]
    out['odd'] = odd
    return out


def _sources(m: np.ndarray, end: int, names: dict) -> np.ndarray:
    """Index into `names` (frame_id -> index, extended) of each message's header.frame_id; the
    string's bytes are those before `end` (its padding zeroed: rclpy leaves it unwritten)."""
    length = _field(m, 8, '<u4').astype(np.int64)
    region = np.array(m[:, 16:4 + end])
    region[np.arange(region.shape[1])[None, :] >= (length - 1)[:, None]] = 0
    if (region == region[0]).all():            # one source (a run without strays): no sorting
        rows, inverse = region[:1], np.zeros(len(region), dtype=np.int64)
    else:
        # A 64-bit hash per row, then unique of those: np.unique(axis=0) of the rows took ~3 s
        # for 300,000 commands.
        weights = np.random.default_rng(0).integers(1, 2**63, region.shape[1], dtype=np.uint64) | np.uint64(1)
        with np.errstate(over='ignore'):
            hashes = (region.astype(np.uint64) * weights).sum(axis=1, dtype=np.uint64)
        _, first, inverse = np.unique(hashes, return_index=True, return_inverse=True)
        rows = region[first]
    index = np.array([names.setdefault(bytes(r).rstrip(b'\0').decode('utf-8', 'replace'), len(names))
                      for r in rows], dtype=np.int64)
    return index[inverse.reshape(-1)]


def applied_sources(command: dict, state: dict | None) -> np.ndarray:
    """Per source of `command`, whether the plant applied any of its commands: PlantState names
    the command applied at each sample (its sample, stamp = the state's stamp - command_age, and
    commanded_voltage), and a command is that one when all three agree (the stamp to 2 ns: the
    age is a float). Without that record (no plant_state, nothing applied) every source counts."""
    n = len(command['sources'])
    if n == 1 or state is None or 'command_sample' not in state:
        return np.ones(n, dtype=bool)
    ok = (state['command_sample'] >= 0) & np.isfinite(state['command_age'])
    if not ok.any():
        return np.ones(n, dtype=bool)
    applied_stamp = state['stamp'][ok] - np.round(state['command_age'][ok] * 1e9).astype(np.int64)
    applied = _command_keys(state['command_sample'][ok], applied_stamp // 1000, state['commanded_voltage'][ok])
    hit = np.zeros(command['stamp'].size, dtype=bool)
    for slack in (-2, 2):
        hit |= np.isin(_command_keys(command['sample'], (command['stamp'] + slack) // 1000, command['voltage']),
                       applied)
    out = np.zeros(n, dtype=bool)
    out[np.unique(command['source'][hit])] = True
    return out


def _command_keys(sample, stamp_us, voltage) -> np.ndarray:
    # (sample, stamp in us, voltage's bits) as one comparable 24-byte value per command
    keys = np.empty(sample.size, dtype=[('s', '<i8'), ('t', '<i8'), ('v', '<i8')])
    keys['s'], keys['t'], keys['v'] = sample, stamp_us, np.ascontiguousarray(voltage, dtype='<f8').view('<i8')
    return keys.view('V24')


def decode_state(raws: list[bytes], *, in_order: bool = False) -> dict:
    """Columns of PlantState messages (in_order: as for decode_encoder)."""
    raws, lay, odd = _by_layout(raws, state_layout)
    m = _matrix(raws, lay['size'])
    T, n = len(raws), lay['n']
    sample = _field(m, lay['sample'], '<u8').astype(np.int64)
    out = {'stamp': _stamps(m), 'sample': sample,
           'position': _field(m, lay['position'], '<f8', n).reshape(T, n),
           'velocity': _field(m, lay['velocity'], '<f8', n).reshape(T, n)}
    for name in ('current', 'voltage', 'power', 'commanded_voltage'):
        out[name] = _field(m, lay[name], '<f8')
    out['at_end_stop'] = _field(m, lay['at_end_stop'], 'u1', lay['nb']).reshape(T, lay['nb']).astype(bool)
    out['timed_out'] = _field(m, lay['command_timed_out'], 'u1').astype(bool)
    out['rejected'] = _field(m, lay['rejected_commands'], '<u4').astype(np.int64)
    out['foreign'] = _field(m, lay['foreign_commands'], '<u4').astype(np.int64)
    out['implausible'] = _field(m, lay['implausible_commands'], '<u4').astype(np.int64)
    out['command_sample'] = _field(m, lay['command_sample'], '<i8')
    out['command_age'] = _field(m, lay['command_age'], '<f8')
    idx = slice(None) if in_order else _dedup(sample)
    out = {k: v[idx] for k, v in out.items()}
    out['odd'] = odd
    return out


# ------------------------------------------------------------------------------------- loading

def load_run(path, need=tuple(NEEDED)) -> RunData:
    """Load a recorder bag (MCAP or sqlite3). Raises BagError (one line) when it cannot be analysed."""
    path = Path(path)
    if not path.exists():
        raise BagError(f'bag {path} does not exist')
    if not path.is_dir():
        raise BagError(f'{path} is not a rosbag2 bag directory')
    if not (path / 'metadata.yaml').is_file():
        dbs = sorted(path.glob('*.db3')) + sorted(path.glob('*.mcap'))
        hint = (f' ({dbs[0].name} is there: the recorder died before its first flush)' if dbs else '')
        raise BagError(f'bag {path} has no metadata.yaml{hint}')
    raws = {}
    samples = {}
    meta = _custom_data(path)
    problems = []
    mcaps = sorted(path.glob('*.mcap'))
    if mcaps:
        raws, samples, problems = _read_mcap(path, mcaps)
    else:
        raws, samples = _read_rosbags(path)
    if not any(samples.values()):
        raise BagError(f'bag {path} is empty (no messages)')
    missing = [NEEDED[t] for t in need if not _has(raws, t)]
    if missing:
        raise BagError(f'bag {path} has no {", ".join(missing)} messages (topics in the bag: '
                       f'{", ".join(f"{k} ({v})" for k, v in samples.items()) or "none"})')
    try:
        encoder = decode_encoder(raws[ENCODER]) if _has(raws, ENCODER) else None
        state = decode_state(raws[STATE]) if _has(raws, STATE) else None
        command = decode_command(raws[COMMAND]) if _has(raws, COMMAND) else None
    except (ValueError, IndexError) as exc:
        raise BagError(f'bag {path}: messages do not decode as flexcart messages ({exc})') from None
    if command is not None:
        if meta.get('mode') == 'lockstep':
            # Lockstep answers a re-published sample again (same value): one per sample and source.
            _, idx = np.unique(np.stack([command['source'], command['sample']]), axis=1, return_index=True)
            idx.sort()
            command = {k: (v[idx] if isinstance(v, np.ndarray) else v) for k, v in command.items()}
        # A second controller's or a stray publisher's commands are in the bag as sent; the run's
        # are those of the sources the plant applied.
        command['applied'] = applied_sources(command, state)[command['source']]
    complete = meta.get('recording') == 'complete'
    data = RunData(path, meta, samples, encoder, state, command, complete, list(problems))
    try:
        data.diagnostics = decode_diagnostics(raws.get(DIAGNOSTICS) or [])
    except (ValueError, IndexError, KeyError, AssertionError) as exc:
        data.problems.append(f'diagnostics do not decode as diagnostic_msgs/DiagnosticArray ({exc})')
    _relative_times(data)
    _find_problems(data)
    return data


def _has(raws: dict, msgtype: str) -> bool:
    return raws.get(msgtype) is not None and len(raws[msgtype]) > 0


def _read_rosbags(path: Path):
    """sqlite3 bags (this recorder's and those of earlier versions): opened and checked by rosbags."""
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError
    if set('#?%') & set(str(path.resolve())):
        # rosbags opens file:<path> unescaped: it would read another file, or create one.
        raise BagError(f"bag {path}: rosbags, which reads sqlite3 bags, cannot open a path with '#', '?' or "
                       "'%' in it; rename or move the bag")
    raws, samples = {}, {}
    try:
        with Reader(path) as reader:
            where = {}
            for c in reader.connections:
                if c.msgtype in NEEDED and c.msgcount:
                    _one_topic_per_type(path, where, c.msgtype, c.topic)
            conns = {c.msgtype: c for c in reader.connections}
            dbs = sorted(path.glob('*.db3'))
            for msgtype, conn in conns.items():
                if msgtype == CLOCK:
                    continue
                if len(dbs) == 1:
                    raws[msgtype] = _sqlite_blobs(dbs[0], conn.topic)
                else:
                    raws[msgtype] = [raw for _, _, raw in reader.messages(connections=[conn])]
                samples[conn.topic] = len(raws[msgtype])
            if CLOCK in conns:
                # Counted from the metadata (as of the last flush): /clock is not analysed.
                samples[conns[CLOCK].topic] = int(conns[CLOCK].msgcount)
    except ReaderError as exc:
        raise BagError(f'bag {path} cannot be read: {exc}') from None
    except (sqlite3.DatabaseError, OSError, EOFError, ValueError, KeyError) as exc:
        raise BagError(f'bag {path} is truncated or corrupt: {type(exc).__name__}: {exc}') from None
    return raws, samples


def _one_topic_per_type(path: Path, where: dict, msgtype: str, topic: str) -> None:
    # Two rigs in one bag (/encoder and /rig2/encoder): the figures would be of whichever came last.
    if where.setdefault(msgtype, topic) != topic:
        raise BagError(f'bag {path} holds {msgtype.rsplit("/", 1)[-1]} on two topics ({where[msgtype]}, {topic}): '
                       'one rig per bag; record one namespace')


def _read_mcap(path: Path, files: list[Path]):
    """MCAP bags, complete or cut short (mcapio reads up to the last complete chunk)."""
    from .mcapio import McapFormatError, scan
    if len(files) > 1:
        raise BagError(f'bag {path} has {len(files)} MCAP files (split bags are not supported)')
    try:
        s = scan(files[0])
    except (McapFormatError, OSError, ValueError) as exc:
        raise BagError(f'bag {path} cannot be read: {exc}') from None
    raws, samples, problems = {}, {}, []
    where = {}
    for cid, ch in sorted(s.channels.items()):
        schema = s.schemas.get(ch.schema_id)
        msgtype = schema.name if schema else ''
        n = s.count(cid)
        samples[ch.topic] = samples.get(ch.topic, 0) + n       # a topic may have channels of two types
        if msgtype in NEEDED and n:
            _one_topic_per_type(path, where, msgtype, ch.topic)
            raws[msgtype] = s.matrix(cid)
        elif msgtype == DIAGNOSTICS and n:
            raws[msgtype] = s.messages(cid)
    if not s.complete:
        lost = s.size - max(s.data_end, s.salvaged_end)
        problems.append(f'the MCAP file {files[0].name} has no index (the recorder was killed or could not '
                        f'write): read its {s.chunks} complete chunks'
                        + (f' and {s.salvaged} messages of a cut-off one' if s.salvaged else '')
                        + (f', {lost} bytes of a cut-off record ignored' if lost else '')
                        + f'; `flexcart bag recover {path}` writes the index')
    return raws, samples, problems


def read_only_sqlite(db) -> sqlite3.Connection:
    """A rosbag2 .db3 opened read-only, its path escaped in the URI: file:<path>?mode=ro with a
    '#' in the path opened the part before it read-write (and created it)."""
    return sqlite3.connect(Path(db).resolve().as_uri() + '?mode=ro', uri=True)


def _sqlite_blobs(db: Path, topic: str) -> list[bytes]:
    """Every message of a topic straight from a rosbag2 sqlite3 file, in recording order.

    rosbags has opened and checked the bag; this only skips its per-message generator, which
    costs ~2.5 us a message (seconds for a 10-minute bag).
    """
    con = read_only_sqlite(db)
    try:
        rows = con.execute('SELECT m.data FROM messages m JOIN topics t ON m.topic_id = t.id '
                           'WHERE t.name = ? ORDER BY m.id', (topic,)).fetchall()
    finally:
        con.close()
    return [r[0] for r in rows]


def read_metadata(path: Path) -> dict:
    """metadata.yaml's rosbag2_bagfile_information, checked as far as flexcart reads it ({} when
    there is no file); BagError, one line, for a file that is no such thing. The file is as
    untrusted as the bag: bytes that are no UTF-8, a mapping that is a string, custom_data that is a
    list were tracebacks."""
    import yaml
    try:
        text = (path / 'metadata.yaml').read_bytes().decode('utf-8')
    except FileNotFoundError:
        return {}
    except (OSError, UnicodeDecodeError) as exc:
        raise BagError(f'bag {path}: metadata.yaml unreadable ({type(exc).__name__})') from None
    try:
        doc = yaml.safe_load(text) or {}
    except yaml.YAMLError:
        raise BagError(f'bag {path}: metadata.yaml is not valid YAML') from None
    info = doc.get('rosbag2_bagfile_information') if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise BagError(f'bag {path}: metadata.yaml has no rosbag2_bagfile_information mapping')
    if not isinstance(info.get('custom_data') or {}, dict):
        raise BagError(f'bag {path}: metadata.yaml custom_data is not a mapping')
    topics = info.get('topics_with_message_count') or []
    if not (isinstance(topics, list) and all(
            isinstance(t, dict) and isinstance(t.get('topic_metadata'), dict)
            and isinstance(t['topic_metadata'].get('name'), str)
            and isinstance(t.get('message_count', 0), int) for t in topics)):
        raise BagError(f'bag {path}: metadata.yaml topics_with_message_count is not a list of topics with counts')
    info['custom_data'] = {str(k): v for k, v in (info.get('custom_data') or {}).items()}
    return info


# The run's description in custom_data that figures are computed from: a plant_rate of 0 divided
# by zero, a duration of 1e308 overflowed, a kp of [1, 2] was a TypeError.
POSITIVE_META = ('plant_rate', 'controller_rate', 'encoder_resolution', 'duration', 'tau')
FINITE_META = ('kp', 'kd', 'setpoint')


def _custom_data(path: Path) -> dict:
    meta = read_metadata(path).get('custom_data', {})
    for key in POSITIVE_META + FINITE_META:
        if key not in meta:
            continue
        try:
            v = float(meta[key])
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v) or (key in POSITIVE_META and not 0 < v <= 1e9):
            raise BagError(f'bag {path}: its custom_data {key} = {meta[key]!r} is not a'
                           + (' positive number' if key in POSITIVE_META else ' finite number'))
    return meta


def _relative_times(data: RunData) -> None:
    t0 = None
    for part in (data.state, data.encoder):
        if part is not None and part['sample'].size and part['sample'][0] == 0:
            t0 = int(part['stamp'][0])
            break
    if t0 is None:
        stamps = [p['stamp'][0] for p in (data.state, data.encoder, data.command) if p is not None and p['stamp'].size]
        t0 = int(min(stamps)) if stamps else 0     # a bag of /clock alone has none
    for part in (data.state, data.encoder, data.command):
        if part is not None:
            part['t'] = (part['stamp'] - t0) * 1e-9
    for status in data.diagnostics:
        status['t'] = (status.pop('stamp') - t0) * 1e-9


def decode_diagnostics(raws: list[bytes]) -> list[dict]:
    """DiagnosticArray messages (a few per second: deserialized one by one with rosbags) as one
    dict per DiagnosticStatus: stamp (ns), name, level (0 OK, 1 WARN, 2 ERROR, 3 STALE), message,
    values."""
    if not raws:
        return []
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    out = []
    for raw in raws:
        msg = store.deserialize_cdr(bytes(raw), DIAGNOSTICS)
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        for st in msg.status:
            level = st.level if isinstance(st.level, int) else int.from_bytes(bytes(st.level), 'little')
            out.append({'stamp': stamp, 'name': st.name, 'level': int(level), 'message': st.message,
                        'values': {kv.key: kv.value for kv in st.values}})
    return out


def _find_problems(data: RunData) -> None:
    p = data.problems
    if data.meta.get('write_error'):
        p.append(f'the recorder could not write the bag ({data.meta["write_error"]}): data up to its last flush only')
    elif not data.complete:
        p.append('the recorder did not close the bag (killed?): data up to its last flush only')
    rate = data.meta_float('plant_rate', 1000.0)
    duration = data.meta_float('duration')
    for name, part in (('encoder', data.encoder), ('plant_state', data.state)):
        if part is None:
            continue
        s = part['sample']
        if s.size and s[0] != 0:
            p.append(f'{name}: starts at sample {int(s[0])}, not 0')
        expected = int(s[-1] - s[0] + 1) if s.size else 0
        if s.size and expected != s.size:
            p.append(f'{name}: {expected - s.size} of {expected} samples missing')
        if part.get('odd'):
            p.append(f'{name}: {part["odd"]} messages with another layout ignored')
        if duration and s.size and s[-1] < round(duration * rate):
            p.append(f'{name}: ends at {s[-1] / rate:.3f} s of the {duration:g} s run')
    c = data.command
    if c is not None and data.meta.get('mode') == 'lockstep' and data.encoder is not None and c['sample'].size:
        d = int(round(rate / data.meta_float('controller_rate', 500.0)))
        last = int(data.encoder['sample'][-1])
        expected = last // d + 1     # 0, d, ... <= last: a last sample on a tick is answered too
        if last % d == 0 and not (duration and last >= round(duration * rate)):
            expected -= 1            # ... at the run's end; a run cut short may stop before the answer
        ticks = np.unique(c['sample'][c['applied']])
        if ticks.size < expected:
            p.append(f'motor_command: {expected - ticks.size} of {expected} controller ticks missing')
