"""`run_graph(..., composed=True)` (`flexcart run --composed`): the lockstep graph as nodes of one
child process and one executor (composed_graph.py), followed and stopped by the launcher.

Why a child process and not the launcher's own: the launcher keeps ROS out of its process
(several run_graph calls in threads of one process, each on its domain; the live scope beside
it), and the child is stopped as every node process is (processes.NodeProcess: SIGINT, then
SIGTERM, then SIGABRT and SIGKILL), so Ctrl-C of `flexcart run` ends it with a clean bag exactly as it ends
the separate processes. The child is its own watcher: it reports the plant's progress and the
recorder's matches as watcher.Watch's JSON lines on its stdout (its logs go to composed.log), so
the launcher's progress line, summary, RunResult and exit codes are those of the separate run.
No start gate: the plant waits for its readers and the controller holds its commands until its
readers are matched, all within one process (nothing there can miss a message).
Lockstep only: realtime nodes pace themselves with wall-clock timers, and in one interpreter the
plant's 1 kHz timer, the controller's 500 Hz grid and the recorder would share one thread.
"""
from __future__ import annotations

import json
import sys
import time

from flexcart_core.errors import FlexcartError

from .launcher import _GraphRun
from .processes import NodeProcess, stops_held

MODULE = 'flexcart_tools.graph.composed'
EXECUTORS = ('events', 'single')


def check_composed(mode: str, executor: str, node_wrappers, node_env, pin_cpus: bool = False) -> None:
    if mode != 'lockstep':
        raise FlexcartError('--composed runs the lockstep graph only (realtime nodes pace themselves with '
                            'wall-clock timers and need a process each): drop --composed or use --mode lockstep')
    if executor not in EXECUTORS:
        raise FlexcartError(f'composed executor must be one of {", ".join(EXECUTORS)}, got {executor!r}')
    if node_wrappers or node_env:
        raise FlexcartError('node_wrappers/node_env start nodes as processes of their own: not with composed')
    if pin_cpus:
        raise FlexcartError('--pin-cpus places separate processes; --composed runs one')


def composed_argv(python: str, argvs: dict, executor: str, namespace: str) -> list[str]:
    """The child's command line from the separate run's: the plant's and the controller's
    `--ros-args ...` (without the executable) and the recorder's options (without the module)."""
    spec = {'plant': argvs['plant'][1:], 'controller': argvs['controller'][1:], 'executor': executor,
            'namespace': namespace, 'recorder': None}
    if 'recorder' in argvs:
        rec = argvs['recorder']
        spec['recorder'] = rec[rec.index('flexcart_recorder.recorder') + 1:]
    return [python, '-X', 'faulthandler', '-m', MODULE, json.dumps(spec)]


class ComposedRun(_GraphRun):
    """One composed run: the child, its events, its end. The result is the separate run's
    RunResult, with returncodes {'composed': status} and the failing node named by the child."""

    def run(self, argvs: dict, envs: dict, wrappers: dict):
        if self.progress:
            print(f'flexcart run: {self.mode}, composed (one process), ROS_DOMAIN_ID={self.domain_id}, '
                  f'logs in {self.log_dir}', file=sys.stderr)
        try:
            self.procs['composed'] = NodeProcess('composed', argvs['composed'], envs['plant'], self.log_dir,
                                                 hold_signals=True, on_line=self.watch.on_line)
            self._follow_composed()
        finally:
            if self.printed:
                print(file=sys.stderr)
            with stops_held():
                self._stop_composed()
        return self._result(time.monotonic())

    def _follow_composed(self) -> None:
        proc, watch = self.procs['composed'], self.watch
        t_call, last_print = time.monotonic(), 0.0
        t_start = t_end = None
        while (code := proc.poll()) is None:
            now = time.monotonic()
            if t_start is None and watch.following.is_set():
                t_start = now            # the plant is up and followed: as the separate run's gate
            if t_end is None and watch.finished.is_set():
                t_end = now
            proc.sample_cpu()
            if now - t_call > self.deadline:
                self.failed, self.message = 'composed', f'no end after {self.deadline:.0f} s wall (stalled?)'
                return
            if self.progress and t_start is not None:
                last_print = self.print_progress(now, t_start, last_print)
            time.sleep(0.02)
        now = time.monotonic()
        # The span by the watch's own event times (the loop above sees them up to a poll late): the
        # plant followed, its last sample out. By the poll's times a run whose first sample comes
        # at once after the gate had a wall time shorter than its first-to-last sample span.
        t_start = watch.events.get('watcher: following the plant', t_start)
        if watch.finished.is_set() and watch.last_progress is not None:
            t_end = watch.last_progress
        self.wall_time = (t_end or now) - (t_start or now)
        self.sim_time = watch.time
        if self.progress:
            print(f'\r  sim {self.sim_time:7.2f} / {self.duration:g} s   wall {self.wall_time:6.1f} s', file=sys.stderr)
            self.printed = False
        if code != 0:
            node, _ = watch.failure or ('composed', '')
            self.failed, self.message = node, proc.how_it_ended(code)

    def _stop_composed(self) -> None:
        proc = self.procs.get('composed')
        if proc is not None:
            proc.sample_cpu()
            self.codes['composed'] = proc.stop()
            self.gone['composed'] = time.monotonic()



def main() -> int:
    # Started with SIGINT/SIGTERM blocked (processes.popen_holding_stop_signals): node_entry takes
    # them over, unblocks them, imports the graph (rclpy, numpy), then runs it.
    from flexcart_runtime.node_entry import run
    return run('flexcart_tools.graph.composed_graph', sys.argv[1:])


if __name__ == '__main__':
    sys.exit(main())
