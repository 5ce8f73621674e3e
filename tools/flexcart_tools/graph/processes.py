"""The launcher's child processes: started with their output in a log file, stopped with
SIGINT, then SIGTERM, then SIGABRT (the stacks of a hung process), then SIGKILL, their CPU time
sampled, their end described."""
from __future__ import annotations

import signal
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

STOP_TIMEOUTS = (5.0, 3.0)     # s after SIGINT, then after SIGTERM, before SIGABRT
# s after SIGABRT before SIGKILL. Every child runs with faulthandler on (node_entry, or -X
# faulthandler), which on SIGABRT writes every thread's Python stack to the child's log before
# the process ends: a node that hangs in its teardown then says where (a SIGKILL says nothing).
ABORT_TIMEOUT = 3.0
NODE_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


# A stop (Ctrl-C, SIGTERM, SIGHUP: the `flexcart` command's handlers, cli.py) that comes while the
# launcher is stopping its processes waits until they are stopped, then is raised again: an
# exception in the middle of the ordered stop would leave the rest running with nobody to stop them.
_held_stops: list[int] | None = None


@contextmanager
def stops_held():
    """Hold the command's stop signals for the block (hold_stop), then raise the first again."""
    global _held_stops
    if _held_stops is not None:        # nested: the outer block raises
        yield
        return
    _held_stops = []
    try:
        yield
    finally:
        held, _held_stops = _held_stops, None
        if held:
            signal.raise_signal(held[0])


def hold_stop(signum: int) -> bool:
    """For a signal handler: True when the signal is held (a stops_held block is running)."""
    if _held_stops is None:
        return False
    _held_stops.append(signum)
    return True


def popen_holding_stop_signals(argv: list[str], **kwargs) -> subprocess.Popen:
    """subprocess.Popen with SIGINT/SIGTERM blocked in the child (a signal mask survives exec).

    The node executables unblock them as soon as their own handlers are in
    (flexcart_runtime.node_entry), so a stop sent while a node is still starting (the interpreter,
    its imports) waits for that moment and then ends it cleanly, instead of interrupting an
    import with a traceback. Only for the node executables: a child that never unblocks would
    ignore every stop until SIGKILL."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, NODE_STOP_SIGNALS)
    try:
        return subprocess.Popen(argv, **kwargs)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class NodeProcess:
    """A child process with its output in `log_dir/<name>.log`.

    hold_signals: start it with SIGINT/SIGTERM blocked (popen_holding_stop_signals).
    on_line: if given, stdout is a pipe and each of its lines goes to on_line (stderr still
    goes to the log); otherwise stdout and stderr go to the log. stdin: as for Popen."""

    def __init__(self, name: str, argv: list[str], env: dict, log_dir: Path, hold_signals: bool = False,
                 pass_fds: tuple = (), on_line=None, stdin=None):
        self.name = name
        self.started = time.monotonic()
        self.log_path = log_dir / f'{name}.log'
        self.log = open(self.log_path, 'w')
        start = popen_holding_stop_signals if hold_signals else subprocess.Popen
        # The child stops when the launcher dies (node_entry.stop_with_launcher).
        from flexcart_runtime.node_entry import stopping_with_this_process
        env = stopping_with_this_process(env)
        self.popen = start(argv, env=env, stdout=self.log if on_line is None else subprocess.PIPE,
                           stderr=self.log if on_line is not None else subprocess.STDOUT, text=True,
                           bufsize=1, start_new_session=True, pass_fds=pass_fds, stdin=stdin)
        self.thread = None
        if on_line is not None:
            self.thread = threading.Thread(target=self._pump, args=(on_line,), daemon=True)
            self.thread.start()
        self.cpu = 0.0
        self.interrupted = False
        self.aborted = False           # stop() had to send SIGABRT
        try:
            import psutil
            self._ps = psutil.Process(self.popen.pid)
        except Exception:  # psutil missing or the process gone: no CPU figures
            self._ps = None

    def _pump(self, on_line) -> None:
        for line in self.popen.stdout:
            on_line(line)

    def sample_cpu(self) -> None:
        """Remember the child's CPU time (s); the last sample before it exits is what is reported."""
        if self._ps is None:
            return
        try:
            t = self._ps.cpu_times()
            self.cpu = t.user + t.system
        except Exception:  # exited between the poll and now
            self._ps = None

    def poll(self):
        return self.popen.poll()

    def interrupt(self) -> None:
        """SIGINT now (stop() then only waits for it before SIGTERM)."""
        if self.popen.poll() is None and not self.interrupted:
            self.interrupted = True
            self.popen.send_signal(signal.SIGINT)

    def stop(self) -> int:
        """SIGINT, then SIGTERM, then SIGABRT, then SIGKILL; the exit status (negative: killed by a
        signal)."""
        for sig, timeout in ((signal.SIGINT, STOP_TIMEOUTS[0]), (signal.SIGTERM, STOP_TIMEOUTS[1]),
                             (signal.SIGABRT, ABORT_TIMEOUT), (signal.SIGKILL, 5.0)):
            if self.popen.poll() is not None:
                break
            try:
                if not (sig == signal.SIGINT and self.interrupted):   # one SIGINT only
                    self.popen.send_signal(sig)
                self.aborted = self.aborted or sig == signal.SIGABRT
            except ProcessLookupError:
                break
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                continue
        code = self.popen.wait()
        if self.thread is not None:
            self.thread.join(timeout=2.0)
        self.log.close()
        return code

    def last_line(self) -> str:
        """The last error line of the log ('' when there is none: never an unrelated INFO line)."""
        if self.popen.poll() is not None and self.thread is not None and self.thread.is_alive():
            # Exited: let the pump write what the process printed last (it ends at the pipe's
            # end). Read at once, the log could lack its last lines (issue 17: "recorder failed:
            # recorder: matched /clock" of a recorder whose log went on to "closed").
            self.thread.join(timeout=2.0)
        try:
            lines = [ln.strip() for ln in self.log_path.read_text().splitlines() if ln.strip()]
        except OSError:
            return ''
        errors = [ln for ln in lines if ('error' in ln.lower() or 'Traceback' in ln or ln.startswith('[FATAL]'))
                  and not ln.startswith(('[INFO]', '[DEBUG]'))]
        return errors[-1] if errors else ''

    def how_it_ended(self, code: int | None = None) -> str:
        """'killed by SIGKILL', 'exited with status 2: <its error line>'."""
        code = self.popen.poll() if code is None else code
        if self.aborted and code is not None and code < 0:
            return (f'did not stop on SIGINT or SIGTERM (hung); ended with SIGABRT, '
                    f'{"then SIGKILL, " if code == -signal.SIGKILL else ""}its threads\' stacks are in {self.log_path}')
        return describe_exit(code, self.last_line())


def describe_exit(code, error_line: str = '') -> str:
    """How a process ended, from its exit status (negative: the signal that killed it)."""
    if code is None:
        return 'still running'
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f'signal {-code}'
        text = f'killed by {name}'
    elif code >= 128 and code - 128 in {s.value for s in signal.Signals}:
        text = f'exited with status {code} (killed by {signal.Signals(code - 128).name} under a wrapper?)'
    else:
        text = f'exited with status {code}'
    return text + (f': {error_line}' if error_line else '')
