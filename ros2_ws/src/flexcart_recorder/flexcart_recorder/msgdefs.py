"""Message types as rosbag2 stores them: the `.msg` text of a type with its dependencies (the
message definition), the RIHS01 type hash, and the header stamp read from the serialized bytes.
"""
from __future__ import annotations

import os
import re
import struct
import sys
from pathlib import Path

MSG_TYPES = {
    'encoder': 'flexcart_msgs/msg/EncoderCounts',
    'motor_command': 'flexcart_msgs/msg/MotorCommand',
    'plant_state': 'flexcart_msgs/msg/PlantState',
    '/clock': 'rosgraph_msgs/msg/Clock',
    'diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',    # the nodes' deadline misses, 1 Hz
}
DEFAULT_TOPICS = tuple(MSG_TYPES)
CUSTOM_MSGS = ('EncoderCounts', 'MotorCommand', 'PlantState')
_STAMP = struct.Struct('<iI')


def msg_dir() -> Path:
    """The flexcart_msgs .msg files: the installed share/ dir, else the source tree beside this package."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory('flexcart_msgs')) / 'msg')
    except Exception:  # no ament index in this process
        pass
    candidates.append(Path(__file__).resolve().parents[2] / 'flexcart_msgs' / 'msg')   # ros2_ws/src
    for c in candidates:
        if all((c / f'{m}.msg').is_file() for m in CUSTOM_MSGS):
            return c
    raise FileNotFoundError('flexcart_msgs .msg files not found (install share/ or ros2_ws/src)')


def msg_file(package: str, name: str) -> Path:
    """The .msg file of package/msg/name: flexcart_msgs from msg_dir(), others from the ament prefixes."""
    if package == 'flexcart_msgs':
        return msg_dir() / f'{name}.msg'
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p] + [sys.prefix]
    for prefix in prefixes:
        path = Path(prefix) / 'share' / package / 'msg' / f'{name}.msg'
        if path.is_file():
            return path
    raise FileNotFoundError(f'{package}/msg/{name}.msg not found in the ament prefixes')


_PRIMITIVES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16', 'int32',
               'uint32', 'int64', 'uint64', 'string', 'wstring'}
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_TYPENAME = re.compile(r'^([a-zA-Z0-9_]+)/(?:msg/)?([a-zA-Z0-9_]+)$')


def message_definition(msgtype: str) -> str:
    """The definition text rosbag2 (Jazzy, LocalMessageDefinitionSource) stores for msgtype.

    The .msg file verbatim (comments included), then each dependency not yet given, depth first
    in sorted order, after a line of 80 '=' and `MSG: <type as written>`.
    """
    seen: set[str] = set()

    def text_of(typename: str) -> tuple[str, str]:
        m = _TYPENAME.match(typename)
        if not m:
            raise ValueError(f'message type {typename!r} not understood')
        return msg_file(m.group(1), m.group(2)).read_text(), m.group(1)

    def expand(typename: str, depth: int) -> str:
        if depth <= 0:
            raise ValueError(f'definition of {msgtype} nests too deep')
        text, package = text_of(typename)
        deps = set()
        for found in _FIELD_TYPE.finditer(text):
            t = found.group(1)
            if t in _PRIMITIVES:
                continue
            deps.add(t if '/' in t else f'{package}/{t}')
        out = text
        for dep in sorted(deps):
            if dep in seen:
                continue
            seen.add(dep)
            out += '\n' + '=' * 80 + '\n' + f'MSG: {dep}\n' + expand(dep, depth - 1)
        return out
    return expand(msgtype, 50)


def typestore():
    """A ROS 2 Jazzy typestore (rosbags) with the flexcart message types registered from their .msg files."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    d = msg_dir()
    types = {}
    for m in CUSTOM_MSGS:
        types.update(get_types_from_msg((d / f'{m}.msg').read_text(), f'flexcart_msgs/msg/{m}'))
    ts.register(types)
    return ts


def type_hash(msgtype: str, ts=None) -> str:
    """RIHS01 type hash (what `ros2 topic info -v` shows and rosbag2 stores)."""
    return (ts or typestore()).hash_rihs01(msgtype)


def stamp_ns(raw: bytes) -> int:
    """Header stamp (ns) of a serialized message whose first field is a builtin_interfaces/Time.

    CDR: 4 bytes of encapsulation header (byte 1 = 1 little endian), then sec int32, nanosec uint32.
    """
    if raw[1] == 1:
        sec, nsec = _STAMP.unpack_from(raw, 4)
    else:
        sec, nsec = struct.unpack_from('>iI', raw, 4)
    return sec * 1_000_000_000 + nsec
