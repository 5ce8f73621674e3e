"""`flexcart run --live` in a real browser: headless Chromium (Debian's, driven by selenium) on
the scope page of a running realtime graph.

The graph runs a pure P law (Kd = 0), so that what the controller must command is known by hand
from the recorded bag: u = clip(Kp (r - y_k), +-5 V) with y_k = counts[-1] * resolution of the
encoder sample k that MotorCommand.sample names (the filtered-derivative form with Kd = 0 is
exactly Kp; after a gain change the controller's bumpless offset decays as 0.67^n per tick,
below 1e-8 V after 0.1 s). The test checks through its own ROS node (GetParameters, not the
scope) that the page's changes reached the controller, and from the bag that the commands
follow the new gain. The run is stopped with Ctrl-C once the checks are done.
"""
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from flexcart_core.params import load_params
from flexcart_tools.scope import browser as scope_browser
from flexcart_tools.bags import load_run
from flexcart_tools.graph.launcher import pick_domain_id
from flexcart_tools.scope.server import port_is_free

ROOT = Path(__file__).resolve().parents[1]
KP0, KP1, STEP0, STEP1 = 40.0, 25.0, 0.01, 0.02
WAIT = 90.0        # s: generous bound for each wait on a loaded 2-core machine (not a speed check)


def wait_for(cond, what, timeout=WAIT, period=0.1):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = cond()
        if got:
            return got
        time.sleep(period)
    raise AssertionError(f'timed out waiting for {what}')


def free_port() -> int:
    import socket
    for _ in range(50):
        with socket.socket() as s:
            s.bind(('127.0.0.1', 0))
            port = s.getsockname()[1]
        if port_is_free('127.0.0.1', port):
            return port
    raise RuntimeError('no free port')


class ControllerProbe:
    """The test's own view of the controller: GetParameters on its real service."""

    def __init__(self, domain_id: int):
        import rclpy
        from rcl_interfaces.srv import GetParameters
        from rclpy.executors import SingleThreadedExecutor
        self.rclpy = rclpy
        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = rclpy.create_node('scope_test_probe', context=self.ctx)
        self.client = self.node.create_client(GetParameters, 'flexcart_pd_controller/get_parameters')
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.Req = GetParameters.Request

    def get(self, name: str) -> float:
        from rclpy.parameter import parameter_value_to_python
        assert self.client.wait_for_service(timeout_sec=WAIT), 'controller parameter service not found'
        fut = self.client.call_async(self.Req(names=[name]))
        self.executor.spin_until_future_complete(fut, timeout_sec=10.0)
        assert fut.done(), 'no answer from the controller'
        return parameter_value_to_python(fut.result().values[0])

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.shutdown(context=self.ctx)


# Installed in the page: counts getComputedStyle calls, rewrites of a <style> element with the
# text it had (a textContent write is one childList record: removed text == added text), and
# placements of renderers' elements that hold nothing but stylesheets.
_PAINT_PROBE_JS = r"""
const p = window.flexcartPaintProbe = {style_reads: 0, same_rewrites: 0, empty_placements: 0,
                                       rewrites: 0, updates0: window.flexcartScope.updates};
const read = window.getComputedStyle;
window.getComputedStyle = function (...args) { p.style_reads += 1; return read.apply(window, args); };
const text = nodes => Array.from(nodes).map(n => n.textContent).join('');
// A renderer's element placed over its bounds, in a shadow root that holds only stylesheets
// (a line, an axis, a grid, a span: drawn on the canvas, nothing in the element to place).
const PLACED = /^\s*:host\s*{\s*position:\s*absolute;\s*left:[^;]*;\s*top:[^;]*;\s*width:[^;]*;\s*height:[^;]*;\s*}\s*$/;
const onlyStyles = root => Array.from(root.children).every(c => c.nodeName === 'STYLE');
const observer = new MutationObserver(records => {
  for (const r of records) {
    if (r.type !== 'childList' || r.target.nodeName !== 'STYLE') continue;
    p.rewrites += 1;
    const before = text(r.removedNodes), after = text(r.addedNodes);
    if (before === after) p.same_rewrites += 1;
    const root = r.target.getRootNode();
    if (PLACED.test(after) && root.host && onlyStyles(root)) p.empty_placements += 1;
  }
});
(function watch(root) {
  observer.observe(root, {childList: true, subtree: true});
  for (const el of root.querySelectorAll('*')) if (el.shadowRoot) watch(el.shadowRoot);
})(document);
"""


def check_paints_leave_the_style_alone(page, updates=25):
    """The page's repaints neither read the CSS cascade nor rewrite stylesheets unchanged.

    BokehJS 3.5+ does both at every paint (bokeh/bokeh#15286): ~900 getComputedStyle calls and
    ~22 same-text stylesheet rewrites per page update on this page (this test on the code before
    the scope's page script), each forcing a style recalculation in a renderer that is busy most
    of the time already; and it places each renderer's element over the renderer's bounds at
    every paint, though a line's, an axis' or a grid's holds nothing (1.4-1.7 such writes per
    update in this test on the code before; floating-point noise alone changes their text).
    The script keeps the answers of the page's static CSS, skips same-text writes and leaves an
    empty element where it was placed first; the expectation is 0 of each, and the bounds below
    (under one per update, a quarter of the updates for the placements) leave room for an
    element that appears while the test watches."""
    page.js(_PAINT_PROBE_JS)
    wait_for(lambda: page.js('return window.flexcartScope.updates - window.flexcartPaintProbe.updates0') >= updates,
             f'{updates} page updates')
    probe = page.js('const p = window.flexcartPaintProbe;'
                    'return Object.assign({updates: window.flexcartScope.updates - p.updates0}, p)')
    assert probe['style_reads'] < probe['updates'], probe
    assert probe['same_rewrites'] < probe['updates'], probe
    assert probe['empty_placements'] <= probe['updates'] // 4, probe
    hooks = page.js('return window.flexcartScope.styleHooks')
    assert hooks == ['VisualProperties._get_css_value', 'PlotView.base_font_size', 'InlineStyleSheet._update',
                     'RendererView.update_position'], \
        f'the page script found only {hooks} of its BokehJS hooks (a BokehJS upgrade moved them?)'


@pytest.fixture
def live_run(tmp_path):
    missing = scope_browser.available()
    if missing:
        pytest.fail(missing)
    port, domain = free_port(), pick_domain_id()
    bag = tmp_path / 'bag'
    log = open(tmp_path / 'run.log', 'w')
    argv = [str(ROOT / 'tools' / 'flexcart'), 'run', '--live', str(port), '--mode', 'realtime',
            '--kp', str(KP0), '--kd', '0', '--setpoint', str(STEP0), '--duration', '300',
            '--domain-id', str(domain), '--bag', str(bag)]
    # SIGINT back to its default in the child: a suite started as a background job of a
    # non-interactive shell (`make test &`) inherits SIGINT ignored, and Python then installs no
    # KeyboardInterrupt handler, so the SIGINT that ends the run below did nothing (two fresh-clone
    # runs hung here at 60 s; SigIgn of the `flexcart run` process had SIGINT set).
    proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            env=dict(os.environ, PYTHONUNBUFFERED='1'),
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    yield {'proc': proc, 'port': port, 'domain': domain, 'bag': bag, 'log': tmp_path / 'run.log'}
    if proc.poll() is None:
        import psutil
        # The nodes and the scope run in sessions of their own: remember them before stopping.
        try:
            children = psutil.Process(proc.pid).children(recursive=True)
        except psutil.Error:
            children = []
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        for child in children:
            try:
                child.kill()
            except psutil.Error:
                pass
    log.close()


def test_scope_page_shows_the_running_graph_and_retunes_the_controller(live_run):
    run_log = live_run['log']
    url = f'http://127.0.0.1:{live_run["port"]}/'
    wait_for(lambda: f'live scope on {url}' in run_log.read_text() or live_run['proc'].poll() is not None,
             'the live scope')
    assert live_run['proc'].poll() is None, run_log.read_text()
    probe = ControllerProbe(live_run['domain'])
    try:
        with scope_browser.Page(url) as page:
            # Every asset from the scope's own server: no other host in the page.
            sources = page.js("return Array.from(document.querySelectorAll('script[src], link[href]'))"
                              ".map(e => e.src || e.href)")
            assert sources and all(s.startswith(url) for s in sources), sources
            wait_for(page.ready, 'the Bokeh document')

            # The traces advance.
            last_t = lambda: (page.column('positions', 't') or [-1.0])[-1]
            t1 = wait_for(lambda: last_t() > 0.5 and last_t(), 'samples on the page')
            wait_for(lambda: last_t() > t1 + 0.5, 'the traces to advance')
            assert len(page.column('electric', 'commanded')) > 0
            check_paints_leave_the_style_alone(page)
            wait_for(lambda: 'kp = <b>40</b>' in (page.model('kp_actual', 'text') or ''), 'the read-back of kp')

            # Refused values: the node's reason is shown, the controller keeps its gain.
            def refusal_of(value):
                # One read of the status per look: read three times, the first read could still see
                # the previous refusal (of nan) and the next ones the new "asking the controller:
                # kp = 5000" (a fresh-clone suite run failed on exactly that).
                status = page.model('kp_status', 'text') or ''
                return 'refused' in status and value in status and status

            for bad in ('nan', '5000'):
                page.type_and_click('kp', bad)
                text = wait_for(lambda: refusal_of(bad), f'the refusal of kp = {bad}')
                assert 'kp' in text and ('range' in text or 'finite' in text), text
                assert probe.get('kp') == KP0
            assert 'kp = <b>40</b>' in page.model('kp_actual', 'text')

            # A new gain through the page.
            t_before = time.time()
            page.type_and_click('kp', str(KP1))
            wait_for(lambda: 'accepted' in (page.model('kp_status', 'text') or ''), 'kp accepted')
            assert probe.get('kp') == KP1
            t_set = time.time()
            wait_for(lambda: 'kp = <b>25</b>' in (page.model('kp_actual', 'text') or ''), 'kp read back as 25')

            # The step button: setpoint to a new value.
            run_t = last_t()
            wait_for(lambda: last_t() > run_t + 0.5, 'half a second with the new gain')
            t_step_before = time.time()
            page.type_and_click('setpoint', str(STEP1))
            wait_for(lambda: 'accepted' in (page.model('setpoint_status', 'text') or ''), 'setpoint accepted')
            assert probe.get('setpoint') == STEP1
            t_step_set = time.time()
            wait_for(lambda: '→ 0.0200 m' in (page.model('stepinfo', 'text') or ''), 'the new step in the stepinfo')
            run_t = last_t()
            wait_for(lambda: last_t() > run_t + 1.0, 'a second of the step')
            page.screenshot(live_run['bag'].parent / 'scope.png')
    finally:
        probe.close()
    proc = live_run['proc']
    proc.send_signal(signal.SIGINT)
    proc.wait(60)

    # The commands follow the gain in force, from the bag (independent of the scope).
    data = load_run(live_run['bag'])
    res = load_params().encoder_resolution
    counts_of = dict(zip(data.encoder['sample'].tolist(), data.encoder['counts'][:, -1].tolist()))
    stamp_of = dict(zip(data.encoder['sample'].tolist(), (data.encoder['stamp'] * 1e-9).tolist()))
    # Header stamps (system clock in realtime), the clock of the test's time.time().
    t_cmd, u, k_cmd = data.command['stamp'] * 1e-9, data.command['voltage'], data.command['sample']

    def window(t0, t1):
        sel = [i for i in np.flatnonzero((t_cmd > t0) & (t_cmd < t1)) if int(k_cmd[i]) in counts_of]
        assert len(sel) > 100, f'only {len(sel)} commands between {t0} and {t1}'
        got = u[sel]
        # A tick that found no sample for encoder_timeout (0.1 s: a stall of this loaded machine)
        # commands 0 V by design; the sample it names is then that old.
        age = np.array([t_cmd[i] - stamp_of[int(k_cmd[i])] for i in sel])
        stale = (age > 0.09) & (got == 0.0)
        # (How many there are says how loaded the machine is, not whether the law holds.)
        assert np.count_nonzero(~stale) > 50, f'{np.count_nonzero(stale)} of {len(sel)} commands at 0 V (stale)'
        return sel, got, stale

    def law(sel, kp, r):
        return np.array([min(max(kp * (r - counts_of[int(k_cmd[i])] * res), -5.0), 5.0) for i in sel])

    def check(t0, t1, kp, r):
        sel, got, stale = window(t0, t1)
        err = np.abs(got - law(sel, kp, r))[~stale]
        assert np.max(err) < 1e-6, (kp, r, np.max(err))

    t_first = data.encoder['stamp'][0] * 1e-9
    check(t_first + 1.0, t_before, KP0, STEP0)          # the first gain, before the click
    check(t_set + 0.1, t_step_before, KP1, STEP0)       # the new gain
    # Through the step: the law with the old setpoint, then from one tick on with the new one.
    sel, got, stale = window(t_step_before, t_step_set + 1.0)
    ok0 = (np.abs(got - law(sel, KP1, STEP0)) < 1e-6) | stale
    ok1 = (np.abs(got - law(sel, KP1, STEP1)) < 1e-6) | stale
    switch = int(np.argmin(ok0)) if not ok0.all() else len(sel)
    assert 0 < switch < len(sel) and ok1[switch:].all()
    assert np.max(np.abs(got[switch:])) > 0.1   # the step drives the cart: KP1 * 0.01 m = 0.25 V
