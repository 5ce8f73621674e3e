"""Real-time scheduling of a node process: SCHED_FIFO for its threads, memory locked.

What real-time ROS 2 deployments do where the machine permits it (ros2_control's controller
manager runs its loop at SCHED_FIFO `thread_priority`, 50 by default, and locks memory; the
real-time working group's guides say the same): a thread at a SCHED_FIFO priority runs as soon as
it is runnable, ahead of every ordinary process (a browser, a recorder behind, a busy loop), and
locked pages never wait for the disk, and a CPU that may not sleep deeply (a PM QoS request of
0 us on /dev/cpu_dma_latency, held while the process runs: what cyclictest and tuned's
latency-performance profile do) wakes a thread in microseconds. Measured on this 2-core VM
(bench/bench_realtime.py): without that request an idle virtual CPU halts, and waking it cost the
quiet machine more jitter than two busy loops did. Linux caps SCHED_FIFO threads at 95 % of the CPU time
(kernel.sched_rt_runtime_us), so a runaway node cannot lock the machine up.

In lockstep a node asks for the wake-up latency alone (no deadlines there, and a SCHED_FIFO
flat-out loop would starve the recorder): each sample hand-off wakes the other node's thread, and
the recorded lockstep run went ~1.2x faster with it (bench/bench_graph.py).

CPU affinity (`cpu_affinity`, as ros2_control's controller manager has it): every thread of the
process on the CPUs listed, an empty list leaving the process on every CPU it may use. Opt-in,
because it helps only a quiet machine: measured on this 2-core VM, recorded 10 s lockstep runs,
alternated, with the plant on one CPU and the controller and the recorder on the other
(`flexcart run --pin-cpus`): 1.22x and 1.28x faster quiet (9 of 10 and 8 of 8 pairs), 0.45x and
0.59x with two busy-loop processes (0 of 6, 1 of 6): a pinned node cannot move away from a busy CPU.

Every thread of the process is set, not only the executor's: the middleware's receive threads
deliver the samples the executor waits for, and threads created later inherit the policy from
the thread that creates them. Not permitted (no CAP_SYS_NICE and `ulimit -r` below the
priority; no CAP_IPC_LOCK and `ulimit -l` too small) is said in the log, once, and the node runs
on at normal priority: a laptop without privileges still runs the graph, with the jitter of an
ordinary process.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import struct
from dataclasses import dataclass, field

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4    # <sys/mman.h>
MAX_PRIORITY = 98                        # 99 is left to the kernel's own watchdogs (as rt guides advise)
CPU_DMA_LATENCY = '/dev/cpu_dma_latency'
_latency_request = None                  # the open file holding the PM QoS request (for the process's life)


@dataclass
class Scheduling:
    """What a process got: the policy of its threads and whether its memory is locked."""
    requested_priority: int
    policy: str = 'SCHED_OTHER'
    priority: int = 0
    threads: int = 0
    memory_locked: bool = False
    cpu_latency_us: int | None = None      # the PM QoS request held (us), None: none
    cpus: tuple[int, ...] = ()             # the CPUs every thread is pinned to, (): not pinned
    problems: list[str] = field(default_factory=list)

    def summary(self) -> str:
        policy = f'{self.policy} {self.priority}' if self.policy == 'SCHED_FIFO' else self.policy
        latency = '' if self.cpu_latency_us is None else f', CPU wake-up latency <= {self.cpu_latency_us} us'
        cpus = f', on CPU {cpu_list(self.cpus)}' if self.cpus else ''
        return f'{policy}, memory {"locked" if self.memory_locked else "not locked"}{latency}{cpus}'


def process_threads() -> list[int]:
    """Thread ids of this process."""
    return sorted(int(t) for t in os.listdir('/proc/self/task'))


def thread_policy(tid: int) -> tuple[str, int]:
    """(policy name, priority) of a thread of any process (tests, the bench)."""
    policy = os.sched_getscheduler(tid)
    names = {os.SCHED_OTHER: 'SCHED_OTHER', os.SCHED_FIFO: 'SCHED_FIFO', os.SCHED_RR: 'SCHED_RR',
             os.SCHED_BATCH: 'SCHED_BATCH', os.SCHED_IDLE: 'SCHED_IDLE'}
    return names.get(policy, str(policy)), os.sched_getparam(tid).sched_priority


def _set_fifo(priority: int, got: Scheduling) -> None:
    param = os.sched_param(priority)
    for tid in process_threads():
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
        except ProcessLookupError:   # the thread ended meanwhile
            continue
        except PermissionError as exc:
            got.problems.append(f'SCHED_FIFO priority {priority} not permitted ({exc.strerror}; needs '
                                f'CAP_SYS_NICE or `ulimit -r` >= {priority})')
            return
        got.threads += 1
    got.policy, got.priority = 'SCHED_FIFO', priority


def _lock_memory(got: Scheduling) -> None:
    # Every page in memory now stays there (the code and data the set-up touched), and so does
    # every page touched later (MCL_ONFAULT): locked as it is faulted in, not all at once. Without
    # ONFAULT the kernel faulted in every mapping whole, each thread's 8 MB stack, the allocator's
    # arenas, every library file (measured: the plant at 470 MB resident instead of 65 MB), memory
    # the node never touches. The samples' code path is touched in the first milliseconds.
    libc = ctypes.CDLL(ctypes.util.find_library('c') or None, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
        got.memory_locked = True
        return
    err = ctypes.get_errno()
    got.problems.append(f'memory not locked (mlockall: {os.strerror(err)}; needs CAP_IPC_LOCK or '
                        '`ulimit -l unlimited`)')


def _request_cpu_latency(us: int, got: Scheduling) -> None:
    global _latency_request
    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
    except OSError as exc:
        got.problems.append(f'CPU wake-up latency not requested ({CPU_DMA_LATENCY}: {exc.strerror})')
        return
    try:
        os.write(fd, struct.pack('i', us))
    except OSError as exc:
        os.close(fd)
        got.problems.append(f'CPU wake-up latency not requested ({CPU_DMA_LATENCY}: {exc.strerror})')
        return
    if _latency_request is not None:
        os.close(_latency_request)
    _latency_request = fd            # the request lasts as long as the file is open
    got.cpu_latency_us = us


def cpu_list(cpus) -> str:
    """'0,2-3' for {0, 2, 3}: the kernel's cpulist format, for messages."""
    cpus, runs = sorted(cpus), []
    for c in cpus:
        if runs and c == runs[-1][1] + 1:
            runs[-1][1] = c
        else:
            runs.append([c, c])
    return ','.join(str(a) if a == b else f'{a}-{b}' for a, b in runs)


def parse_cpu_list(text: str) -> tuple[int, ...]:
    """'1', '0,2' or '2-3' (the kernel's cpulist format) -> sorted CPU numbers; ValueError naming
    what is wrong."""
    cpus = set()
    for part in text.split(','):
        first, dash, last = part.strip().partition('-')
        if not first.isdecimal() or (dash and not last.isdecimal()):
            raise ValueError(f'not a CPU list: {text!r} (e.g. 1, 0,2 or 2-3)')
        a, b = int(first), int(last or first)
        if b < a:
            raise ValueError(f'not a CPU list: {text!r} ({part.strip()} runs backwards)')
        cpus.update(range(a, b + 1))
    return tuple(sorted(cpus))


def _pin(cpus, got: Scheduling) -> None:
    allowed = os.sched_getaffinity(0)
    missing = sorted(set(cpus) - allowed)
    if missing:
        got.problems.append(f'cpu_affinity {cpu_list(cpus)} not possible (CPU {cpu_list(missing)} is not among '
                            f'the CPUs this process may use, {cpu_list(allowed)}); on every CPU')
        return
    for tid in process_threads():
        try:
            os.sched_setaffinity(tid, cpus)
        except ProcessLookupError:   # the thread ended meanwhile
            continue
        except OSError as exc:
            got.problems.append(f'cpu_affinity {cpu_list(cpus)} not set ({exc.strerror})')
            return
    got.cpus = tuple(sorted(set(cpus)))


def apply(priority: int, lock_memory: bool, logger=None, cpu_latency_us: int = -1, cpu_affinity=()) -> Scheduling:
    """Put every thread of this process at SCHED_FIFO `priority` (0: leave the scheduling alone),
    lock its memory (current and future pages) when asked, and hold a PM QoS request that no CPU
    takes longer than `cpu_latency_us` to wake (-1: none; machine-wide, for as long as this
    process runs: idle CPUs then poll instead of halting, which costs power), and pin every thread
    to the CPUs of `cpu_affinity` (empty: not pinned). Logs one line (info when all was
    permitted, a warning naming what was not and why) and returns what the process got."""
    if not 0 <= priority <= MAX_PRIORITY:
        raise ValueError(f'priority must be 0 (normal scheduling) or 1..{MAX_PRIORITY}, got {priority}')
    got = Scheduling(requested_priority=priority)
    if priority > 0:
        _set_fifo(priority, got)
    if lock_memory:
        _lock_memory(got)
    if cpu_latency_us >= 0:
        _request_cpu_latency(cpu_latency_us, got)
    if cpu_affinity:
        _pin(cpu_affinity, got)
    if logger is not None and (priority > 0 or lock_memory):
        if got.problems:
            logger.warning('real-time set-up not permitted, running on: ' + '; '.join(got.problems)
                           + f' (now {got.summary()})')
        else:
            logger.info(f'real-time set-up: {got.summary()} ({got.threads} threads)')
    elif logger is not None and (cpu_latency_us >= 0 or cpu_affinity):
        # The wake-up latency request and the pinning alone (lockstep): a failure costs speed, not deadlines.
        for problem in got.problems:
            logger.warning(problem + ', running on')
        if got.cpu_latency_us is not None:
            logger.info(f'CPU wake-up latency <= {cpu_latency_us} us requested (PM QoS, while the node runs)')
        if got.cpus:
            logger.info(f'pinned to CPU {cpu_list(got.cpus)} (every thread)')
    return got
