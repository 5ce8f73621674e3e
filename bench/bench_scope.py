"""Benchmark of the live scope: the realtime graph with the scope attached and without, same run.

Each repeat runs the realtime graph (1 kHz plant, 500 Hz PD, recorder) twice, alternating:
  A  without the scope;
  B  with `flexcart run --live`'s scope process attached (subscribed before the plant starts)
     and a headless Chromium showing its page for the whole run (--no-browser: the scope only).
From each bag (the first 2 s skipped, as bench/bench_graph.py does): the achieved encoder and
motor_command rates, their period jitter p99, the encoder-to-command age p50/p99 (MotorCommand
stamp minus the stamp of the sample it used), samples lost, plant samples at 0 V from command
timeouts. The medians over the repeats are printed per condition with the ratio B/A.
For B also what the page saw (in the browser): stream updates per second and the lag, the age
of the newest point when the browser got it (Date.now() minus the sample's stamp: plant ->
scope -> websocket -> BokehJS), p50/p90/p99; the scope's CPU and the browser's (chromedriver and the
Chromium processes it started).

    python bench/bench_scope.py [--seconds 20] [--repeats 3] [--no-browser]
"""
import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'tools'))

from flexcart_tools.graph.launcher import pick_domain_id, run_graph  # noqa: E402
from flexcart_tools.scope.server import LiveScope, port_is_free  # noqa: E402
from realtime_run import SKIP, realtime_figures  # noqa: E402

KP, KD, STEP = 40.0, 1.8, 0.01


def figures(bag: Path) -> dict:
    _, f = realtime_figures(bag, SKIP)
    ages = f['ages']
    return {
        'encoder rate (Hz)': f['encoder rate'],
        'motor_command rate (Hz)': f['command rate'],
        'encoder jitter p99 (ms)': f['encoder jitter p99'],
        'command jitter p99 (ms)': f['command jitter p99'],
        'encoder-to-command age p50 (ms)': 1e3 * np.percentile(ages, 50),
        'encoder-to-command age p99 (ms)': 1e3 * np.percentile(ages, 99),
        'encoder samples lost': f['encoder samples lost'],
        'samples at 0 V (command timeout)': f['samples at 0 V'],
    }


def browser_cpu_seconds(page) -> float:
    """CPU seconds (user + system) so far of chromedriver and every Chromium process it started."""
    import psutil
    total = 0.0
    try:
        root = psutil.Process(page.driver.service.process.pid)
        for p in [root] + root.children(recursive=True):
            try:
                t = p.cpu_times()
                total += t.user + t.system
            except psutil.Error:
                pass
    except psutil.Error:
        pass
    return total


class BrowserWatch(threading.Thread):
    """Keeps a headless Chromium on the page and samples window.flexcartScope once a second."""

    def __init__(self, url: str, nice: int = 10):
        super().__init__(daemon=True)
        self.url, self.nice = url, nice
        self.samples = []          # (time, updates, lags, transit, browser CPU s)
        self.error = None
        self.stop_flag = threading.Event()

    def run(self):
        try:
            from flexcart_tools.scope.browser import Page
            # The browser yields to the graph as the scope does (niceness 10): on this 2-core
            # machine it is the one process the rig would not share in a lab.
            with Page(self.url, nice=self.nice) as page:
                while not page.ready() and not self.stop_flag.is_set():
                    time.sleep(0.2)
                while not self.stop_flag.wait(1.0):
                    s = page.stats()
                    self.samples.append((time.monotonic(), s['updates'], list(s['lags']),
                                         list(s.get('transit', [])), browser_cpu_seconds(page)))
        except Exception as exc:   # report, do not hide
            self.error = f'{type(exc).__name__}: {exc}'

    def summary(self, seconds: float) -> dict:
        # The part of the run when samples flowed: the updates counter moved.
        moving = [x for a, x in zip(self.samples, self.samples[1:]) if x[1] > a[1]]
        if len(moving) < 3:
            return {}
        first, last = moving[0], moving[-1]
        n = last[1] - first[1]
        lags = np.array(last[2][-n:]) * 1e3 if n else np.array([np.nan])
        transit = np.array(last[3][-n:]) * 1e3 if n and last[3] else np.array([np.nan])
        cpu = (last[4] - first[4]) / (last[0] - first[0])
        return {'page updates/s': n / (last[0] - first[0]),
                'browser CPU (% of a core)': 100 * cpu,
                'page lag p50 (ms)': float(np.percentile(lags, 50)),
                'page lag p90 (ms)': float(np.percentile(lags, 90)),
                'page lag p99 (ms)': float(np.percentile(lags, 99)),
                # of which server -> browser (the update's send to its arrival in BokehJS)
                'transit p50 (ms)': float(np.percentile(transit, 50)),
                'transit p99 (ms)': float(np.percentile(transit, 99))}


def one_run(seconds: float, bag: Path, with_scope: bool, browser: bool, port: int, nice: int = 10) -> dict:
    live = watch = None
    domain = pick_domain_id()
    extra = {}
    try:
        if with_scope:
            live = LiveScope(domain_id=domain, port=port, log_path=bag.parent / f'{bag.name}-scope.log')
            url = live.start()
            if browser:
                watch = BrowserWatch(url, nice)
                watch.start()
                time.sleep(3.0)          # the page is up before the run starts
        r = run_graph(KP, KD, STEP, seconds, mode='realtime', bag=bag, domain_id=domain, progress=False,
                      extra_readers=1 if with_scope else 0)
        if not r.ok:
            raise SystemExit(f'run failed: {r.failed}: {r.message}')
        if live is not None:
            import psutil
            try:
                t = psutil.Process(live.popen.pid).cpu_times()
                extra['scope CPU (% of a core)'] = 100 * (t.user + t.system) / (r.wall_time + 3.0)
            except psutil.Error:
                pass
        if watch is not None:
            watch.stop_flag.set()
            watch.join(30)
            if watch.error:
                print(f'  browser: {watch.error}')
            extra.update(watch.summary(seconds))
    finally:
        if watch is not None:
            watch.stop_flag.set()
        if live is not None:
            live.stop()
    out = figures(bag)
    out.update(extra)
    out['load average (1 min)'] = os.getloadavg()[0]
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--seconds', type=float, default=20.0)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--no-browser', action='store_true', help='attach the scope without a page open')
    ap.add_argument('--port', type=int, default=5099)
    ap.add_argument('--browser-nice', type=int, default=10,
                    help="the browser's niceness (default 10, the scope's; 0: a user's browser as it starts)")
    args = ap.parse_args()
    if not port_is_free('127.0.0.1', args.port):
        print(f'port {args.port} is in use; --port')
        return 2
    tmp = Path(tempfile.mkdtemp(prefix='bench-scope-'))
    runs = {'A': [], 'B': []}
    for i in range(args.repeats):
        for cond in ('A', 'B'):
            res = one_run(args.seconds, tmp / f'{cond}{i}', cond == 'B', not args.no_browser, args.port,
                          args.browser_nice)
            runs[cond].append(res)
            print(f'run {i + 1} {cond}: ' + ', '.join(f'{k} {v:.3g}' for k, v in res.items()), flush=True)
    what = 'scope + headless Chromium page' if not args.no_browser else 'scope, no page'
    print(f'\nrealtime graph, {args.seconds:g} s x {args.repeats} (median); A = without the scope, B = {what}')
    keys = [k for k in runs['A'][0] if k != 'load average (1 min)']
    print(f'  {"figure":36s} {"A":>10s} {"B":>10s} {"B/A":>7s}')
    for k in keys:
        a = statistics.median(r[k] for r in runs['A'])
        b = statistics.median(r[k] for r in runs['B'])
        ratio = f'{b / a:.3f}' if a else '-'
        print(f'  {k:36s} {a:10.3f} {b:10.3f} {ratio:>7s}')
    loads = [r['load average (1 min)'] for c in runs.values() for r in c]
    print(f'  machine load average (1 min) at the runs: {", ".join(f"{x:.1f}" for x in loads)} (2 cores)')
    for k in runs['B'][0]:
        if k not in keys and k != 'load average (1 min)':
            vals = [r[k] for r in runs['B'] if k in r]
            print(f'  {k:36s} {"":10s} {statistics.median(vals):10.1f}   (runs: {", ".join(f"{v:.0f}" for v in vals)})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
