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

--interleave N: instead, one realtime run of N pairs of windows (`--window` s each, default 30),
A and B alternating within the run in the order ABBA BAAB ... so that a drift of the machine over
the run falls on both alike; the scope (and its page) is started at the start of each B window
and stopped at its end. Each window's figures leave out its first `--settle` s (default 10: the
scope's and the browser's start-up, or their shutdown in the A window after a B) and, in B, the
time until the page shows moving traces. Printed: the median over the windows of each condition,
B/A, the median of the B/A ratios of the windows' pairs, and an A/A control: the A windows of
the even pairs against those of the odd pairs, the same statistic with no scope in either, so
that a B/A can be read against the noise of the machine within the same run.

    python bench/bench_scope.py --interleave 14 [--window 30] [--settle 10]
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

    def summary(self, seconds: float, since: float = 0.0) -> dict:
        # The part of the run when samples flowed (the updates counter moved), from `since`
        # (time.monotonic()) on.
        moving = [x for a, x in zip(self.samples, self.samples[1:]) if x[1] > a[1] and x[0] >= since]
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


# ---------------------------------------------------------------- A and B interleaved in one run
def window_figures(d, a_ns: int, b_ns: int) -> dict:
    """The figures of `figures` over the samples stamped in [a_ns, b_ns) (system time, realtime)."""
    enc, cmd, st = d.encoder, d.command, d.state
    em = (enc['stamp'] >= a_ns) & (enc['stamp'] < b_ns)
    cm = (cmd['stamp'] >= a_ns) & (cmd['stamp'] < b_ns)
    e, c = enc['stamp'][em] * 1e-9, cmd['stamp'][cm] * 1e-9
    de, dc = np.diff(e), np.diff(c)
    # The stamp of the sample each command used (the encoder samples are in order).
    used = cmd['sample'][cm]
    i = np.clip(np.searchsorted(enc['sample'], used), 0, enc['sample'].size - 1)
    found = enc['sample'][i] == used
    ages = (cmd['stamp'][cm][found] - enc['stamp'][i[found]]) * 1e-9
    s = enc['sample'][em]
    sm = (st['stamp'] >= a_ns) & (st['stamp'] < b_ns)
    return {
        'encoder rate (Hz)': 1.0 / np.mean(de),
        'motor_command rate (Hz)': 1.0 / np.mean(dc),
        'encoder jitter p99 (ms)': 1e3 * np.percentile(np.abs(de - 1e-3), 99),
        'command jitter p99 (ms)': 1e3 * np.percentile(np.abs(dc - 2e-3), 99),
        'encoder-to-command age p50 (ms)': 1e3 * np.percentile(ages, 50),
        'encoder-to-command age p99 (ms)': 1e3 * np.percentile(ages, 99),
        'encoder samples lost': float(int(s[-1] - s[0] + 1) - s.size),
        'samples at 0 V (command timeout)': float(np.count_nonzero(st['timed_out'][sm])),
    }


class WindowSchedule(threading.Thread):
    """Starts and stops the scope (and its page) by the clock while the realtime graph runs:
    `pairs` pairs of `window` s windows from `t0` (time.time()), in the order ABBA BAAB ..."""

    def __init__(self, t0: float, pairs: int, window: float, settle: float, domain: int, port: int,
                 browser: bool, nice: int, log_dir: Path):
        super().__init__(daemon=True)
        self.t0, self.pairs, self.window, self.settle = t0, pairs, window, settle
        self.domain, self.port, self.browser, self.nice, self.log_dir = domain, port, browser, nice, log_dir
        self.windows = []       # cond, pair, measured from / to (ns), and B's page and scope figures
        self.error = None
        self.abort = threading.Event()

    @staticmethod
    def order(pair: int) -> tuple:
        # ABBA BAAB: A before B in half the pairs, and each half spread over the run.
        return ('A', 'B') if pair % 4 in (0, 3) else ('B', 'A')

    def _sleep_until(self, t: float) -> bool:
        return not self.abort.wait(max(0.0, t - time.time()))

    def run(self):
        live = watch = None
        try:
            k = 0
            for pair in range(self.pairs):
                for cond in self.order(pair):
                    start, end = self.t0 + k * self.window, self.t0 + (k + 1) * self.window
                    k += 1
                    if not self._sleep_until(start):
                        return
                    w = {'cond': cond, 'pair': pair, 'from': start + self.settle, 'to': end}
                    if cond == 'B':
                        live = LiveScope(domain_id=self.domain, port=self.port,
                                         log_path=self.log_dir / f'scope-{pair}.log')
                        url = live.start()
                        if self.browser:
                            watch = BrowserWatch(url, self.nice)
                            watch.start()
                    if not self._sleep_until(end):
                        return
                    if cond == 'B':
                        import psutil
                        try:
                            t = psutil.Process(live.popen.pid).cpu_times()
                            w['scope CPU (% of a core)'] = 100 * (t.user + t.system) / (end - start)
                        except psutil.Error:
                            pass
                        if watch is not None:
                            watch.stop_flag.set()
                            watch.join(30)
                            moving = [x for a, x in zip(watch.samples, watch.samples[1:]) if x[1] > a[1]]
                            if watch.error or not moving:
                                raise RuntimeError(f'pair {pair}: the page showed no moving traces '
                                                   f'({watch.error or "no update"})')
                            # Measured once the page shows moving traces (and after the settle time).
                            since = max(moving[0][0] + 1.0, time.monotonic() - (time.time() - w['from']))
                            w['from'] = since - time.monotonic() + time.time()
                            w.update(watch.summary(self.window, since))
                            watch = None
                        live.stop()
                        live = None
                    self.windows.append(w)
        except Exception as exc:   # report, do not hide
            self.error = f'{type(exc).__name__}: {exc}'
        finally:
            if watch is not None:
                watch.stop_flag.set()
                watch.join(30)
            if live is not None:
                live.stop()


def interleaved(pairs: int, window: float, settle: float, browser: bool, port: int, nice: int) -> int:
    from flexcart_tools.bags import load_run
    tmp = Path(tempfile.mkdtemp(prefix='bench-scope-'))
    bag, domain = tmp / 'run', pick_domain_id()
    lead = 5.0                       # s: the graph's start-up, before the first window
    duration = lead + 2 * pairs * window + 1.0
    print(f'one realtime run of {duration:.0f} s: {pairs} pairs of {window:g} s windows (ABBA BAAB ...), '
          f'the first {settle:g} s of each left out; load average {os.getloadavg()[0]:.1f}', flush=True)
    schedule = WindowSchedule(time.time() + lead, pairs, window, settle, domain, port, browser, nice, tmp)
    schedule.start()
    try:
        r = run_graph(KP, KD, STEP, duration, mode='realtime', bag=bag, domain_id=domain, progress=False)
    finally:
        schedule.abort.set()
        schedule.join(60)
    if not r.ok:
        print(f'run failed: {r.failed}: {r.message}')
        return 1
    if schedule.error:
        print(f'the scope schedule failed: {schedule.error}')
        return 1
    d = load_run(bag)
    rows, page = [], []        # the graph's figures per window; B's page and scope figures
    for w in schedule.windows:
        f = window_figures(d, int(w['from'] * 1e9), int(w['to'] * 1e9))
        extra = {k: v for k, v in w.items() if k not in ('cond', 'pair', 'from', 'to')}
        rows.append((w['cond'], w['pair'], f))
        if w['cond'] == 'B':
            page.append(extra)
        print(f'pair {w["pair"] + 1} {w["cond"]} ({w["to"] - w["from"]:.1f} s): '
              + ', '.join(f'{k} {v:.3g}' for k, v in {**f, **extra}.items()), flush=True)
    what = 'scope + headless Chromium page' if browser else 'scope, no page'
    print(f'\nrealtime graph, one run, {pairs} pairs of {window:g} s windows, median over the windows; '
          f'A = without the scope, B = {what}')
    keys = list(rows[0][2])
    by = {c: [f for cc, _, f in rows if cc == c] for c in 'AB'}
    pair_of = {(c, p): f for c, p, f in rows}
    a_even = [f for c, p, f in rows if c == 'A' and p % 2 == 0]
    a_odd = [f for c, p, f in rows if c == 'A' and p % 2 == 1]
    print(f'  {"figure":36s} {"A":>9s} {"B":>9s} {"B/A":>7s} {"pairs B/A p50 [p25-p75]":>26s} {"A/A control":>11s}')
    for k in keys:
        a = statistics.median(f[k] for f in by['A'])
        b = statistics.median(f[k] for f in by['B'])
        ratios = [pair_of[('B', p)][k] / pair_of[('A', p)][k] for p in range(pairs)
                  if ('A', p) in pair_of and ('B', p) in pair_of and pair_of[('A', p)][k]]
        aa = (statistics.median(f[k] for f in a_even) / statistics.median(f[k] for f in a_odd)
              if a_even and a_odd and statistics.median(f[k] for f in a_odd) else float('nan'))
        q = (f'{np.percentile(ratios, 50):.3f} [{np.percentile(ratios, 25):.3f}-{np.percentile(ratios, 75):.3f}]'
             if ratios else '-')
        print(f'  {k:36s} {a:9.3f} {b:9.3f} {(f"{b / a:.3f}" if a else "-"):>7s} {q:>26s} {aa:11.3f}')
    for k in page[0]:
        vals = [x[k] for x in page if k in x]
        print(f'  {k:36s} {"":9s} {statistics.median(vals):9.1f}   (windows: {min(vals):.0f}-{max(vals):.0f})')
    print(f'  machine load average (1 min) at the end: {os.getloadavg()[0]:.1f} (2 cores)')
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument('--seconds', type=float, default=20.0)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--no-browser', action='store_true', help='attach the scope without a page open')
    ap.add_argument('--port', type=int, default=5099)
    ap.add_argument('--browser-nice', type=int, default=10,
                    help="the browser's niceness (default 10, the scope's; 0: a user's browser as it starts)")
    ap.add_argument('--interleave', type=int, default=0, metavar='PAIRS',
                    help='one run of PAIRS pairs of windows, A and B alternating within it (above)')
    ap.add_argument('--window', type=float, default=30.0, help='s per window of --interleave')
    ap.add_argument('--settle', type=float, default=10.0, help='s left out at the start of each window')
    args = ap.parse_args()
    if not port_is_free('127.0.0.1', args.port):
        print(f'port {args.port} is in use; --port')
        return 2
    if args.interleave:
        if args.window <= args.settle + 5:
            print('--window must be at least --settle + 5 s')
            return 2
        return interleaved(args.interleave, args.window, args.settle, not args.no_browser, args.port,
                           args.browser_nice)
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
