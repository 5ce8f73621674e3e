"""A Ctrl-C sent to a `flexcart` process at a chosen moment of its run (tests of stops)."""
import signal
import time


def ctrl_c_when(proc, ready, timeout: float = 120.0):
    """SIGINT (what Ctrl-C in a terminal sends the CLI) to `proc` once ready() is true; its
    (stdout, stderr) once it has ended. It must still run when ready; killed if it hangs."""
    try:
        t0 = time.monotonic()
        while not ready() and proc.poll() is None and time.monotonic() - t0 < timeout:
            time.sleep(0.005)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        return proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
