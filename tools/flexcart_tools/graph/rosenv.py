"""The ROS environment of a flexcart checkout, computed rather than sourced.

`environment()` gives the variables a process needs to import rclpy and flexcart_msgs and to
find the workspace packages: what sourcing install/setup.bash plus the venv would give, and
the project's network hygiene (DDS discovery on loopback unless the user asks otherwise).
"""
from __future__ import annotations

import os
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]   # tools/flexcart_tools/graph/rosenv.py
VENV = ROOT / '.venv'
WS_INSTALL = ROOT / 'ros2_ws' / 'install'
WS_PACKAGES = ('flexcart_msgs', 'flexcart_core', 'flexcart_runtime', 'flexcart_plant', 'flexcart_controller',
               'flexcart_recorder')
PY_SITE = f'lib/python{sys.version_info.major}.{sys.version_info.minor}/site-packages'
# Set by the bootstrapper of the ROS wheels once it has rebuilt LD_LIBRARY_PATH; a child that
# inherits it but gets another LD_LIBRARY_PATH cannot load rclpy, so children start without it.
BOOTSTRAP_GUARD = '_ROS_WHEELS_BOOTSTRAP_COMPLETE'
MARKER = 'FLEXCART_ENV'

# The only way to widen DDS discovery: FLEXCART_DISCOVERY_RANGE (or `flexcart --discovery-range`).
# An inherited ROS_AUTOMATIC_DISCOVERY_RANGE is overridden, because the default range sends
# discovery packets out of the machine's network interface.
DEFAULT_DISCOVERY_RANGE = 'LOCALHOST'
# OFF is left out: its nodes discover no other node, not even on this host, so no graph could run.
DISCOVERY_RANGES = ('LOCALHOST', 'SUBNET', 'SYSTEM_DEFAULT')


def bad_discovery_range() -> str | None:
    """Why FLEXCART_DISCOVERY_RANGE (or --discovery-range) cannot be used, or None. rcl falls
    back to LOCALHOST on a value it does not know, with a warning in each node's log only."""
    value = os.environ.get('FLEXCART_DISCOVERY_RANGE')
    if value is None or value in DISCOVERY_RANGES:
        return None
    why = ' (no node would discover another, not even on this host)' if value == 'OFF' else ''
    return (f'discovery range {value[:40]!r} is not one of {", ".join(DISCOVERY_RANGES)}{why} '
            '(FLEXCART_DISCOVERY_RANGE or --discovery-range)')


# Fast DDS defaults for every flexcart process (environment() points FAST*_DEFAULT_PROFILES_FILE
# at them; the launcher writes its own copy into each run's log folder).
# Heartbeats: a reliable writer announces what it sent with a heartbeat every 3 s by default, and
# a reader delivers in order: one sample lost in transit holds back everything after it until the
# next heartbeat, and a writer that exits before it loses them all. 20 ms heartbeats bound that
# stall, and make wait_for_all_acked() at the end of a run return promptly.
# Transport: user data over UDP on the loopback, not Fast DDS's shared memory. A shared-memory
# port is guarded by a mutex that lives in /dev/shm; a process SIGKILLed while it holds the mutex
# of its own port (its receive thread takes it for every message) leaves it locked, and every
# send to that port then waits for the 1 s lock timeout, again and again, inside the sender's
# publish() and under its participant's send lock, so the sender reaches nobody for seconds
# (gdb of a silent controller after its plant was killed: the publishing thread in
# pthread_mutex_timedlock under SharedMemManager::Port::try_push, the event and receive threads
# waiting for it; issue 17). A dead process's UDP socket holds no lock anyone else needs. (With
# ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, rmw_fastrtps adds the shared-memory transport itself,
# so it cannot be removed here; a default unicast locator list of UDPv4 alone keeps the nodes
# from listening on it, and discovery already runs over UDP.) `shared_memory=True` keeps the old
# transport, for comparison in the benchmarks. A user's own node on the graph (a probe, a
# viewer) run in `flexcart env` gets the same profile, so the plant's death cannot stall it either.
# NACK suppression: a sample sent to a remote reliable reader is "underway" until the writer's
# nack-suppression timer of that reader fires (NACKs of it meanwhile are ignored: it is in flight).
# Fast DDS's default duration is 0, so every sample restarted an idle timer, and each restart
# woke the participant's event thread: 7 wakes of the plant's per lockstep tick (51,000 voluntary
# context switches in 1.5 s, against 3,600 of its main thread), each taking the writer's mutex
# from the publishing thread. With 5 ms the timer runs once per 5 ms at most and the restarts of
# the samples in between cost nothing: the plant's event thread woke 1,000 times in 1.5 s, and a
# recorded separate lockstep run was 1.39x faster (alternated pairs, 6 of 6). A lost sample is
# still repaired at the reader's next NACK (the 20 ms heartbeats below ask for one), at most 5 ms
# later than before. Local readers (one process: the composed graph) have no such timer.
# Blocking: a keep-all writer (the lockstep data writers, flexcart_runtime.data_qos) with 5000
# samples unacknowledged blocks in publish() until a reader catches up, at most max_blocking_time
# (Fast DDS's default: 0.1 s), then fails; 5 s lets a recorder starved for seconds catch up.
# Keep-last writers (realtime) never block on their history.
_HEARTBEATS = """  <publisher profile_name="flexcart_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>20000000</nanosec></heartbeatPeriod>
      <nackResponseDelay><sec>0</sec><nanosec>0</nanosec></nackResponseDelay>
      <nackSupressionDuration><sec>0</sec><nanosec>5000000</nanosec></nackSupressionDuration>
    </times>
    <qos>
      <reliability>
        <max_blocking_time><sec>5</sec><nanosec>0</nanosec></max_blocking_time>
      </reliability>
    </qos>
  </publisher>
  <subscriber profile_name="flexcart_reader" is_default_profile="true">
    <times>
      <heartbeatResponseDelay><sec>0</sec><nanosec>0</nanosec></heartbeatResponseDelay>
    </times>
  </subscriber>
"""
# Discovery: Fast DDS announces a new participant at once and 5 more times (its defaults: 100 ms
# apart), then every 3 s. A participant created later than that first 0.5 s of another's learns
# of it only from its next periodic announcement: the nodes started together, the plant (the slowest to
# import) made its participant up to ~0.5 s after the recorder's, and on a loaded machine the
# recorder matched the plant's topics 3 s late, start-up ~4.1 s instead of ~1.3 s (2 busy loops,
# 3 of 4 runs; also 2 of 15 quiet runs). The same announcements 200 ms apart cover 1 s
# (measured: 4 of 4 loaded runs 1.27-1.6 s), with no more discovery traffic than the defaults:
# a profile of 30 announcements 50 ms apart, then every 1 s, had also cut start-up, but in the
# suite a test process then hung in rcl_node_fini: rmw's destroy_participant spinning in
# DomainParticipant::set_listener while a UDP receive thread sat in
# PDPListener::onNewCacheChangeAdded waiting for a mutex (gdb), i.e. a participant torn down
# while a discovery message was being processed, which more discovery traffic makes likelier.
ANNOUNCEMENTS = 5                   # initial announcements of a participant (Fast DDS's default)
ANNOUNCEMENT_PERIOD_NS = 200_000_000
_DISCOVERY = (f"""      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>{ANNOUNCEMENTS}</count>
            <period><sec>0</sec><nanosec>{ANNOUNCEMENT_PERIOD_NS}</nanosec></period>
          </initialAnnouncements>
        </discovery_config>
      </builtin>
""")
_UDP_ONLY = """      <defaultUnicastLocatorList>
        <locator><udpv4/></locator>
      </defaultUnicastLocatorList>
"""


def fastdds_profiles(shared_memory: bool = False) -> str:
    """The Fast DDS XML profile of the nodes (see above)."""
    return ('<?xml version="1.0" encoding="UTF-8" ?>\n'
            '<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">\n'
            '  <participant profile_name="flexcart_participant" is_default_profile="true">\n'
            '    <rtps>\n' + _DISCOVERY + ('' if shared_memory else _UDP_ONLY) + '    </rtps>\n'
            '  </participant>\n' + _HEARTBEATS + '</profiles>\n')


def fastdds_profiles_file(directory: Path, shared_memory: bool = False) -> Path:
    """Write the Fast DDS profile into `directory`; the file to point FASTRTPS_DEFAULT_PROFILES_FILE at."""
    path = Path(directory) / 'fastdds_profiles.xml'
    path.write_text(fastdds_profiles(shared_memory))
    return path


def _join(front: list[str], existing: str | None) -> str:
    parts = [p for p in front if p]
    for p in (existing or '').split(os.pathsep):
        if p and p not in parts:
            parts.append(p)
    return os.pathsep.join(parts)


def _python_paths(prefix: Path) -> list[str]:
    """site-packages of an installed package, plus the target of its egg-link if it has one.

    `colcon build --symlink-install` installs ament_python packages as an egg-link to
    build/<pkg> (which symlinks the sources); a PYTHONPATH entry does not read .egg-link files,
    so the target is added explicitly.
    """
    site = prefix / PY_SITE
    paths = [str(site)]
    for link in sorted(site.glob('*.egg-link')) if site.is_dir() else []:
        target = link.read_text().splitlines()[0].strip()
        if target:
            paths.append(target)
    return paths


PATH_VARIABLES = ('AMENT_PREFIX_PATH', 'PYTHONPATH', 'LD_LIBRARY_PATH', 'PATH', 'CMAKE_PREFIX_PATH')
PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def without_other_checkout(env: dict[str, str]) -> dict[str, str]:
    """`env` without what another checkout's `flexcart env` put there (its MARKER names it): its
    path entries and its Fast DDS profile. Mixed in behind this checkout's, its packages are
    shadowed only as long as both have the same modules, and its profile was taken for the user's."""
    other = env.get(MARKER)
    if not other or other == str(ROOT):
        return env
    env = dict(env)
    prefix = other.rstrip('/') + '/'
    for name in PATH_VARIABLES:
        if name in env:
            env[name] = os.pathsep.join(p for p in env[name].split(os.pathsep)
                                        if p and not (p + '/').startswith(prefix))
    for name in PROFILE_VARIABLES:
        if env.get(name, '').startswith(prefix):
            env.pop(name)
    env.pop(MARKER)
    return env


def environment(base: dict[str, str] | None = None, discovery_range: str | None = None) -> dict[str, str]:
    """A copy of `base` (default os.environ) with the flexcart ROS environment applied (and another
    checkout's, when `base` has one, taken out first: without_other_checkout)."""
    env = without_other_checkout(dict(os.environ if base is None else base))
    pkgs = [WS_INSTALL / p for p in WS_PACKAGES]
    env['AMENT_PREFIX_PATH'] = _join([str(p) for p in pkgs] + [str(VENV)], env.get('AMENT_PREFIX_PATH'))
    env['PYTHONPATH'] = _join([d for p in pkgs for d in _python_paths(p)] + [str(ROOT / 'tools')],
                              env.get('PYTHONPATH'))
    env['LD_LIBRARY_PATH'] = _join([str(WS_INSTALL / 'flexcart_msgs' / 'lib')], env.get('LD_LIBRARY_PATH'))
    env['PATH'] = _join([str(VENV / 'bin')], env.get('PATH'))
    env['RMW_IMPLEMENTATION'] = 'rmw_fastrtps_cpp'
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = (discovery_range or env.get('FLEXCART_DISCOVERY_RANGE')
                                            or DEFAULT_DISCOVERY_RANGE)
    env.pop('ROS_LOCALHOST_ONLY', None)  # deprecated; the range above says it
    env.pop(BOOTSTRAP_GUARD, None)
    env.pop(REEXEC_GUARD, None)
    # The project's Fast DDS profile, unless the user points Fast DDS at one of their own.
    ours = str(ROOT / '.cache' / 'fastdds_profiles.xml')
    if env.get('FASTRTPS_DEFAULT_PROFILES_FILE', ours) in ('', ours):
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = env['FASTDDS_DEFAULT_PROFILES_FILE'] = str(_shared_profiles_file())
    env[MARKER] = str(ROOT)
    return env


def _shared_profiles_file() -> Path:
    """ROOT/.cache/fastdds_profiles.xml with the current profile (rewritten only when it differs)."""
    path = ROOT / '.cache' / 'fastdds_profiles.xml'
    text = fastdds_profiles()
    try:
        if path.read_text() == text:
            return path
    except OSError:
        pass
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'{path.name}.{os.getpid()}')
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


REEXEC_GUARD = 'FLEXCART_REEXEC'


def ensure_environment() -> None:
    """Re-exec this process once with the flexcart environment if it does not have it yet."""
    if os.environ.get(MARKER) == str(ROOT) and os.environ.get(BOOTSTRAP_GUARD):
        os.environ.pop(REEXEC_GUARD, None)     # not for the children
        return
    if os.environ.get(REEXEC_GUARD) == str(ROOT):
        # Re-executed once and still without the ROS wheels' bootstrap: this Python is not the
        # checkout's set-up venv. It re-executed itself for ever at 100 % of a core, silent
        # (`python -m flexcart_tools.cli` with PYTHONPATH at a checkout never set up).
        sys.stderr.write(f'flexcart: error: {sys.executable} does not get the environment of {ROOT}: '
                         f'is it set up (make setup there), and is this its .venv\'s python?\n')
        raise SystemExit(2)
    env = environment()
    env[REEXEC_GUARD] = str(ROOT)
    os.execve(sys.executable, sys.orig_argv, env)


def bootstrapped_ld_path(existing: str | None) -> str | None:
    """LD_LIBRARY_PATH as the ROS wheels' bootstrapper (ros_wheels_bootstrapper, run from a .pth
    file at every start of the venv's Python) would build it for this venv: `existing`, the
    venv's lib/ and every site-packages/ros_*.libs. None when the venv has no such folders (no
    ROS wheels: let the bootstrapper do its own thing)."""
    site = VENV / PY_SITE
    libs = sorted(str(p.resolve()) for p in site.glob('ros_*.libs') if p.is_dir()) if site.is_dir() else []
    if not libs:
        return None
    return _join(libs + [str(VENV / 'lib')], existing)


def child_environment(bootstrapped: bool = True, **overrides: str) -> dict[str, str]:
    """The environment for a node or recorder process started by the tools.

    bootstrapped: give the child the library path the ROS wheels' bootstrapper would compute and
    its guard variable, so the child's Python does not re-exec itself once at start-up (one
    interpreter start fewer per process: measured in bench/bench_startup.py). Only for children
    that run this venv's Python (the node executables and the recorder)."""
    env = environment()
    if bootstrapped:
        ld = bootstrapped_ld_path(env.get('LD_LIBRARY_PATH'))
        if ld is not None:
            env['LD_LIBRARY_PATH'] = ld
            env[BOOTSTRAP_GUARD] = '1'
    env.update({k: str(v) for k, v in overrides.items()})
    return env


EXPORTED = ('AMENT_PREFIX_PATH', 'PYTHONPATH', 'LD_LIBRARY_PATH', 'PATH', 'RMW_IMPLEMENTATION',
            'ROS_AUTOMATIC_DISCOVERY_RANGE', 'FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE',
            MARKER)


def shell_exports(env: dict[str, str] | None = None) -> str:
    env = env or environment()
    lines = [f'export {k}={shlex.quote(env[k])}' for k in EXPORTED]
    # Variables the current shell might carry that would break rclpy in children.
    lines.append(f'unset {BOOTSTRAP_GUARD} ROS_LOCALHOST_ONLY')
    return '\n'.join(lines)
