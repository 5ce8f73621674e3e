"""The web side of `flexcart scope`: one Bokeh server page, every asset served by it.

`serve(...)` runs a Bokeh server (tornado, websockets) on `address:port` with one page at `/`.
BokehJS comes from the bokeh wheel and is served by the server itself (`/static/...`): nothing
is loaded from the network, so the page works offline. Each open page gets the decimated
points and the newest sample from `ScopeData` every UPDATE_PERIOD (its own cursor, so two tabs
both see everything) and streams them into its plots (`ColumnDataSource.stream` with a
rollover of the window).

Controls call the controller's parameter services through `ScopeNode.set_parameter`; the
answer (accepted, or the node's reason for refusing) and the parameters read back from the
node afterwards are what the page shows, never the typed text.

Also `python -m flexcart_tools.scope.server --domain-id N ...`: what `flexcart run --live`
starts beside the graph (prints `scope: ready URL` once it listens and is subscribed).
Tuning on a slow machine (environment): FLEXCART_SCOPE_UPDATE_MS (page update period, 40) and
FLEXCART_SCOPE_POINT_PERIOD (s of run time per plotted point, 0.01).
"""
from __future__ import annotations

import argparse
import html
import math
import os
import signal
import sys
import time

from .data import ELECTRIC_COLUMNS, POSITION_COLUMNS, PageCursor, ScopeData, format_step_info

UPDATE_PERIOD_MS = int(os.environ.get('FLEXCART_SCOPE_UPDATE_MS', 40))       # page updates: 25 a second
INFO_EVERY = 5              # stepinfo, notes, parameters: every 5th update (5 a second)
STATUS_EVERY = 5            # the status line (run time, sample age): every 5th of those (1 a second)
POINT_PERIOD = float(os.environ.get('FLEXCART_SCOPE_POINT_PERIOD', 0.01))  # s of run time per point (100/s a trace)
DEFAULT_PORT = 5006
SCOPE_NICE = 10            # the scope process runs at this niceness (the graph at 0)
DEFAULT_WINDOW = 10.0
WINDOW_RANGE = (1.0, 60.0)
ANSWER_TIMEOUT_S = 5.0      # s before the page says a parameter call got no answer

# The page-wide object both page scripts write to (whichever runs first makes it), as `s`.
_SCOPE_STATE_JS = "const s = window.flexcartScope || (window.flexcartScope = {updates: 0, lags: [], transit: []});"
# Counts the page's stream updates and the age of the newest point (realtime stamps are the
# system clock): window.flexcartScope, read by the browser test and the benchmark.
_COUNT_JS = _SCOPE_STATE_JS + """
s.updates += 1;
const w = source.data['wall'], sent = source.data['sent'];
if (w.length) {
  const now = Date.now() / 1000;
  s.lags.push(now - w[w.length - 1]);
  s.transit.push(now - sent[sent.length - 1]);
  if (s.lags.length > 2000) { s.lags.shift(); s.transit.shift(); }
}
"""


# BokehJS (3.5 and later) reads each visual property of each glyph, axis and grid (line colour,
# width, alpha, ...) through getComputedStyle at every paint, so that --bk-* CSS variables can
# theme the canvas (bokeh/bokeh#15286, open), reads each plot's font size the same way for every
# axis label it measures and draws, and rewrites its annotations' stylesheets with the text they
# already have. Each of these forces a style recalculation: together the headless renderer's
# busiest part after painting on this page. The page's CSS does not change once its elements are
# in the document, so each element's answers are read once and kept, a stylesheet is written
# only when its text changes, and an empty element of a renderer drawn on the canvas is placed
# once. If a BokehJS upgrade moves a hook, the page warns in the console and paints as before
# (window.flexcartScope.styleHooks lists the hooks in place; the browser test checks all four).
STYLE_HOOKS_JS = """
(function () {
  """ + _SCOPE_STATE_JS + """
  s.styleHooks = [];
  const cache = new WeakMap();  // element -> Map(what -> value)
  function kept(el, what, read) {
    if (!el.isConnected) return read();  // not styled yet: ask again later
    let values = cache.get(el);
    if (values === undefined) cache.set(el, values = new Map());
    let value = values.get(what);
    if (value === undefined) values.set(what, value = read());
    return value;
  }
  function prototype(module, cls) {
    try { return Bokeh.require(module)[cls].prototype; } catch (e) { return null; }
  }
  const visual = prototype('core/visuals/visual', 'VisualProperties');
  if (visual != null && typeof visual._get_css_value === 'function') {
    const read = visual._get_css_value;
    visual._get_css_value = function (name) {
      return kept(this.obj.el, this.css_prefix + name, () => read.call(this, name));
    };
    s.styleHooks.push('VisualProperties._get_css_value');
  }
  const plot = prototype('models/plots/plot_canvas', 'PlotView');
  const font = plot && Object.getOwnPropertyDescriptor(plot, 'base_font_size');
  if (font != null && typeof font.get === 'function') {
    Object.defineProperty(plot, 'base_font_size', {configurable: true, get() {
      return kept(this.el, 'font-size', () => font.get.call(this));
    }});
    s.styleHooks.push('PlotView.base_font_size');
  }
  const sheet = prototype('core/dom', 'InlineStyleSheet');
  if (sheet != null && typeof sheet._update === 'function') {
    const update = sheet._update;
    sheet._update = function (css) {
      if (this.el.textContent !== css) update.call(this, css);
    };
    s.styleHooks.push('InlineStyleSheet._update');
  }
  // Each renderer's element is placed over its bounds at every paint (a stylesheet written when
  // the data's edge moves, or by floating-point noise alone: 71.00000000000011px, then
  // 70.99999999999989px). Lines, axes, grids and spans are drawn on the canvas: their elements
  // hold nothing but stylesheets, so once placed they are left where they are.
  const renderer = prototype('models/renderers/renderer', 'RendererView');
  if (renderer != null && typeof renderer.update_position === 'function') {
    const place = renderer.update_position;
    const empty = root => root != null && Array.prototype.every.call(root.children, c => c.nodeName === 'STYLE');
    renderer.update_position = function () {
      if (this.flexcartPlaced && empty(this.shadow_el)) return;
      place.call(this);
      this.flexcartPlaced = true;
    };
    s.styleHooks.push('RendererView.update_position');
  }
  if (s.styleHooks.length < 4) console.warn('flexcart scope: BokehJS style hooks in place only for', s.styleHooks);
})();
"""


def _page_template():
    from jinja2 import Template
    return Template('''{% extends base %}
{% block contents %}
<div style="display: flex; flex-direction: column; gap: 4px; font-family: sans-serif">
  <div>{{ embed(roots.top) }}</div>
  <div style="display: flex; gap: 16px; align-items: flex-start">
    <div style="flex: 1 1 auto; min-width: 500px">{{ embed(roots.plots) }}</div>
    <div style="flex: 0 0 360px">{{ embed(roots.controls) }}</div>
  </div>
</div>
{% endblock %}
{% block postamble %}<script>{{ style_hooks_js }}</script>{% endblock %}''')


def _fmt(v) -> str:
    if isinstance(v, float):
        return f'{v:g}' if math.isfinite(v) else str(v)
    return '—' if v is None else html.escape(str(v))


def make_app(node, data: ScopeData, *, window: float = DEFAULT_WINDOW, title: str = 'flexcart scope'):
    """The Bokeh application function (one document per page) for `node` and `data`."""
    def modify(doc):
        ScopePage(doc, node, data, window, title).show()
    return modify


def _fig(x_range, ylabel: str, height: int, **kw):
    from bokeh.plotting import figure
    f = figure(height=height, sizing_mode='stretch_width', x_range=x_range, tools='pan,box_zoom,reset,save',
               x_axis_label='run time (s)', y_axis_label=ylabel, output_backend='canvas', **kw)
    f.toolbar.logo = None
    return f


def _heading(title: str, entries) -> 'Div':
    """A plot's title and legend as static HTML above it: BokehJS draws a canvas legend anew at
    every update, which cost ~20 % of a core in headless Chromium (the page fed 1 kHz synthetic
    samples: 105 % of a core with the three legends, 82 % without); a Div that never changes
    costs nothing after it is laid out once."""
    from bokeh.models import Div
    keys = ' &nbsp; '.join(f'<span style="color:{color}">{"╌╌" if dashed else "━━"} {html.escape(label)}</span>'
                          for label, color, dashed in entries)
    return Div(text=f'<b>{html.escape(title)}</b> &nbsp; {keys}', height=20, sizing_mode='stretch_width',
               styles={'font-size': '13px'})


def _limits(f, limit: float) -> None:
    from bokeh.models import Span
    for loc in (limit, -limit):
        f.add_layout(Span(location=loc, dimension='width', line_color='#d62728', line_dash='dashed'))


def _put(div, text) -> None:
    if div.text != text:
        div.text = text


class ScopePage:
    """One page (Bokeh document): the traces, the texts, the controls and their updates."""

    def __init__(self, doc, node, data: ScopeData, window: float, title: str):
        from bokeh.models import ColumnDataSource, CustomJS, DataRange1d
        self.doc, self.node, self.data, self.title = doc, node, data, title
        self.state = {'cursor': {'positions': PageCursor(), 'electric': PageCursor()}, 'ticks': 0, 'resets': data.resets,
                      'window': float(window), 'refreshes': 0}
        self.pos_cols = POSITION_COLUMNS + ('sent',)
        self.pos_src = ColumnDataSource({k: [] for k in self.pos_cols}, name='positions')
        self.el_src = ColumnDataSource({k: [] for k in ELECTRIC_COLUMNS}, name='electric')
        self.pos_src.js_on_change('streaming', CustomJS(args={'source': self.pos_src}, code=_COUNT_JS))
        self.x_range = DataRange1d(follow='end', follow_interval=self.state['window'], range_padding=0)

    def show(self) -> None:
        """The document's roots, its first contents and the periodic update."""
        from bokeh.layouts import column
        plots = self._plots()
        texts = self._texts()
        controls = [self._control('kp', 'Kp (V/m)', 'set Kp'), self._control('kd', 'Kd (V·s/m)', 'set Kd'),
                    self._control('setpoint', 'setpoint (m, from start-up)', 'step')]
        self.actual = {key: actual for key, (_, actual) in zip(('kp', 'kd', 'setpoint'), controls)}
        doc = self.doc
        # Three roots, placed by the page template: a Div that changes makes BokehJS lay its
        # root out again, and the plots must not be part of that.
        doc.add_root(column(texts['header'], texts['status'], name='top', sizing_mode='stretch_width'))
        doc.add_root(column(*plots, name='plots', sizing_mode='stretch_width'))
        doc.add_root(column(*(box for box, _ in controls), self._window_spinner(), texts['stepinfo'], texts['notes'],
                            texts['params'], name='controls', width=360))
        doc.template = _page_template()
        doc.template_variables['style_hooks_js'] = STYLE_HOOKS_JS
        doc.title = self.title
        self.update()
        self.refresh()
        doc.add_periodic_callback(self.update, UPDATE_PERIOD_MS)

    def _plots(self) -> list:
        """The three plots, each under its heading (title and legend as HTML: _heading)."""
        from bokeh.models import DataRange1d, Range1d
        pos, el, limits = self.pos_src, self.el_src, self.data.limits
        f_pos = _fig(self.x_range, 'position (m, from start-up)', 240,
                     y_range=DataRange1d(min_interval=0.004, range_padding=0.15))
        f_pos.line('t', 'setpoint', source=pos, color='#888888', line_dash='dashed', line_width=2)
        f_pos.line('t', 'active', source=pos, color='#1f77b4', line_width=2)
        f_pos.line('t', 'passive', source=pos, color='#d62728', line_width=2)
        vlim = limits.voltage_limit
        f_v = _fig(self.x_range, 'voltage (V)', 190, y_range=Range1d(-1.15 * vlim, 1.15 * vlim))
        f_v.line('t', 'commanded', source=el, color='#2ca02c', line_width=4, alpha=0.6)
        f_v.line('t', 'voltage', source=el, color='#9467bd', line_width=1.5)
        _limits(f_v, vlim)
        ilim = limits.max_current
        f_i = _fig(self.x_range, 'current (A)', 170, y_range=DataRange1d(min_interval=2.4 * ilim, range_padding=0.1))
        f_i.line('t', 'current', source=el, color='#ff7f0e', line_width=2)
        _limits(f_i, ilim)
        limit = ('limits', '#d62728', True)
        return [_heading('cart positions (encoder)', [('setpoint', '#888888', True), ('active cart', '#1f77b4', False),
                                                      ('passive cart', '#d62728', False)]), f_pos,
                _heading(f'commanded and motor voltage (±{vlim:g} V limits)',
                         [('commanded', '#2ca02c', False), ('motor', '#9467bd', False), limit]), f_v,
                _heading(f'motor current ({ilim:g} A recommended maximum)', [('current', '#ff7f0e', False), limit]),
                f_i]

    def _texts(self) -> dict:
        from bokeh.models import Div
        # Every text has a fixed size and is assigned only when it changed: a Div that changes
        # makes BokehJS lay its root out again (measured: with the texts in the plots' root,
        # rewritten 5 times a second, the page's lag went from ~60 ms to ~370 ms).
        self.texts = {
            'header': Div(text=f'<b>{html.escape(self.title)}</b>', name='header'),
            'status': Div(text='waiting for the graph…', name='status', width=1000, height=20),
            'notes': Div(text='', name='notes', styles={'color': '#b00000', 'font-weight': 'bold'}, width=340,
                         height=70),
            'stepinfo': Div(text='', name='stepinfo', width=340, height=150),
            'params': Div(text='', name='params', width=340, height=160)}
        return self.texts

    def _control(self, name: str, label: str, button_label: str):
        """A value the controller takes through its parameter service: box, button, what the
        controller has, its answer. Returns (the control's layout, the 'controller has' Div)."""
        from bokeh.layouts import column, row
        from bokeh.models import Button, Div, TextInput
        box = TextInput(title=label, name=f'{name}_input', css_classes=[f'fc-{name}-input'], width=150)
        button = Button(label=button_label, name=f'{name}_button', css_classes=[f'fc-{name}-button'],
                        width=110, button_type='primary')
        actual = Div(text='', name=f'{name}_actual', css_classes=[f'fc-{name}-actual'], width=320, height=18)
        answer = Div(text='', name=f'{name}_status', css_classes=[f'fc-{name}-status'], width=320, height=36)
        button.on_click(lambda *_: self._apply(name, box, answer))
        return column(row(box, button), actual, answer), actual

    def _apply(self, name: str, box, answer) -> None:
        doc = self.doc
        text = (box.value or '').strip()
        try:
            value = float(text)
        except ValueError:
            answer.text = f'<span style="color:#b00000">not a number: {html.escape(text)!s}</span>'
            return
        answer.text = f'asking the controller: {name} = {_fmt(value)} …'

        def done(ok, reason):
            msg = (f'<span style="color:#006000">accepted: {name} = {_fmt(value)}</span>' if ok else
                   f'<span style="color:#b00000">refused by the controller: {html.escape(reason)}</span>')
            doc.add_next_tick_callback(lambda: _put(answer, msg))
        self.node.set_parameter(name, value, done)
        asking = answer.text

        def no_answer():
            if answer.text == asking:
                _put(answer, '<span style="color:#b00000">no answer from the controller within '
                             f'{ANSWER_TIMEOUT_S:g} s</span>')
        doc.add_timeout_callback(no_answer, int(ANSWER_TIMEOUT_S * 1000))

    def _window_spinner(self):
        from bokeh.models import Spinner
        win = Spinner(title='window (s)', low=WINDOW_RANGE[0], high=WINDOW_RANGE[1], step=1,
                      value=self.state['window'], name='window', width=100)

        def on_window(attr, old, new):
            # What a page sends is untrusted (any websocket client can set the model): NaN made
            # every later update of the page fail, and it was the shared window of every page.
            w = self.state['window']
            try:
                if new is not None and math.isfinite(float(new)):
                    w = min(max(float(new), WINDOW_RANGE[0]), WINDOW_RANGE[1])
            except (TypeError, ValueError):
                pass
            if w != new:
                win.value = w                   # the page shows the window in use
            self.state['window'] = w
            self.x_range.follow_interval = w
        win.on_change('value', on_window)
        return win

    def update(self) -> None:
        # What the middleware holds is taken first, so the newest point sent is the newest sample
        # (the periodic take alone left it up to TAKE_PERIOD old at each update, ~10 ms on average;
        # and page_points adds that sample to the decimated points, each up to POINT_PERIOD old).
        self.node.take()
        # One websocket message per update: the streams (and the 5 Hz text) combined.
        self.doc.hold('combine')
        try:
            self._stream()
        finally:
            self.doc.unhold()

    def _stream(self) -> None:
        data, state = self.data, self.state
        if data.resets != state['resets']:        # a new plant run: start the traces again
            state['resets'] = data.resets
            self.pos_src.data = {k: [] for k in self.pos_cols}
            self.el_src.data = {k: [] for k in ELECTRIC_COLUMNS}
        # Points a second: the decimated ones and, at each update, the newest sample.
        rollover = int(state['window'] * (1 / POINT_PERIOD + 1000 / UPDATE_PERIOD_MS) * 1.1) + 10
        for kind, src in (('positions', self.pos_src), ('electric', self.el_src)):
            cols, state['cursor'][kind] = data.page_points(kind, state['cursor'][kind])
            if cols['t']:
                if kind == 'positions':     # when the server sent it (the page's lag split)
                    cols['sent'] = [time.time()] * len(cols['t'])
                src.stream(cols, rollover=rollover)
        state['ticks'] += 1
        if state['ticks'] % INFO_EVERY == 1:
            self.refresh()

    def refresh(self) -> None:
        data, texts = self.data, self.texts
        rows = ''.join(f'<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>'
                       for k, v in format_step_info(data.step_info()))
        _put(texts['stepinfo'], f'<b>latest step (passive cart)</b><table>{rows}</table>')
        _put(texts['notes'], '<br>'.join(html.escape(n) for n in data.notes(self.state['window'])))
        ctl, seen, plant = self.node.snapshot()
        age = time.monotonic() - seen if seen is not None else None
        lag = time.time() - data.latest_wall if math.isfinite(data.latest_wall) else math.nan
        self.state['refreshes'] += 1
        if self.state['refreshes'] % STATUS_EVERY == 1:
            _put(texts['status'], f'controller {self.node.controller_name}: '
                 + ('not found' if age is None else ('up' if age < 3.0 else f'silent for {age:.0f} s'))
                 + f' · plant: {plant.get("mode", "?")}, {_fmt(plant.get("rate"))} Hz'
                 + f' · run time {max(data.latest_t, 0.0):.2f} s'
                 + (f' · newest sample {1000 * lag:.0f} ms old' if 0 <= lag < 10 else '')
                 + f' · page updates {1000 // UPDATE_PERIOD_MS}/s')
        for key, actual in self.actual.items():
            _put(actual, f'controller has: {key} = <b>{_fmt(ctl.get(key))}</b>')
        fixed = ('tau', 'pd_form', 'derivative_on', 'prefilter_tau', 'rate_limit', 'rate', 'voltage_limit', 'mode')
        _put(texts['params'], '<b>fixed at the controller\'s start-up</b> (read back)<br>'
             + '<br>'.join(f'{k} = {_fmt(ctl.get(k))}' for k in fixed))


def nodelay_first(open_handler):
    """A websocket handler's open() that first turns Nagle's algorithm off on its connection."""
    def open_without_nagle(self, *args, **kwargs):
        self.set_nodelay(True)
        return open_handler(self, *args, **kwargs)
    open_without_nagle.without_nagle = True
    return open_without_nagle


def websockets_without_nagle() -> None:
    """Bokeh's websocket handler leaves Nagle's algorithm on (tornado's default: "call
    set_nodelay(True) once the websocket connection is established" for low latency). A page
    update is several small websocket frames; with Nagle on, the later ones wait for the
    browser's delayed ACK of the first, up to ~40 ms. Measured (the page fed 1 kHz synthetic
    samples, headless Chromium, 40 ms updates): server-to-page transit p50 28 ms -> 2 ms, p99
    47 -> 35 ms. Applied to Bokeh's handler class in this process (the scope's own)."""
    from bokeh.server.views.ws import WSHandler
    if not getattr(WSHandler.open, 'without_nagle', False):
        WSHandler.open = nodelay_first(WSHandler.open)


def serve(node, data: ScopeData, *, port: int = DEFAULT_PORT, address: str = '127.0.0.1',
          window: float = DEFAULT_WINDOW, title: str = 'flexcart scope', on_ready=None) -> None:
    """Run the page's server until SIGINT/SIGTERM. on_ready(url) once it listens."""
    from bokeh.application import Application
    from bokeh.application.handlers.function import FunctionHandler
    from bokeh.server.server import Server
    from tornado.ioloop import IOLoop

    app = Application(FunctionHandler(make_app(node, data, window=window, title=title)))
    host = address if address not in ('0.0.0.0', '::', '') else '*'
    origins = [f'{h}:{port}' for h in ('127.0.0.1', 'localhost')] + ([f'*:{port}'] if host == '*' else
                                                                       [f'{address}:{port}'])
    websockets_without_nagle()
    io_loop = IOLoop.current()
    server = Server({'/': app}, io_loop=io_loop, port=port, address=address,
                    allow_websocket_origin=origins, check_unused_sessions_milliseconds=2000,
                    unused_session_lifetime_milliseconds=4000)
    server.start()
    # The samples are taken in this loop (ScopeNode.take): no second thread per sample.
    from tornado.ioloop import PeriodicCallback
    from .node import TAKE_PERIOD
    taker = PeriodicCallback(node.take, TAKE_PERIOD * 1000.0)
    taker.start()
    shown = '127.0.0.1' if address in ('0.0.0.0', '') else address
    url = f'http://{shown}:{port}/'

    def stop(signum, frame):
        io_loop.add_callback_from_signal(io_loop.stop)
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    from flexcart_runtime.node_entry import stop_with_launcher
    stop_with_launcher()       # started by `flexcart run --live`: a SIGTERM when that process dies
    try:
        if on_ready:
            on_ready(url)
        io_loop.start()
    finally:
        taker.stop()
        for s, h in old.items():
            signal.signal(s, h)
        server.stop()


def run_scope(*, domain_id: int, namespace: str = '', port: int = DEFAULT_PORT, address: str = '127.0.0.1',
              window: float = DEFAULT_WINDOW, on_ready=None) -> int:
    """Attach to the graph on `domain_id`/`namespace` and serve the page until interrupted."""
    from .node import RosThread
    # The scope must not slow the graph: on a busy machine the plant and the controller go first.
    try:
        os.nice(SCOPE_NICE)
    except OSError:
        pass
    data = ScopeData(period=POINT_PERIOD, window=window)
    ros = RosThread(data, domain_id=domain_id, namespace=namespace)
    ns = namespace if namespace.startswith('/') else '/' + namespace
    try:
        serve(ros.node, data, port=port, address=address, window=window,
              title=f'flexcart scope · ROS_DOMAIN_ID {domain_id} · namespace {ns}', on_ready=on_ready)
    finally:
        ros.stop()
    return 0


def port_is_free(address: str, port: int) -> bool:
    return listen_problem(address, port) is None


def listen_problem(address: str, port: int) -> str | None:
    """Why the page could not listen on address:port ('in use', or the system's reason), or None."""
    import errno
    import socket
    with socket.socket(socket.AF_INET6 if ':' in address else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((address, port))
        except socket.gaierror as exc:
            return f'address {address!r} does not resolve ({exc.strerror})'
        except OSError as exc:
            return 'in use' if exc.errno == errno.EADDRINUSE else f'cannot listen on {address}: {exc.strerror}'
    return None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='python -m flexcart_tools.scope.server',
                                     description='the live scope page (what `flexcart run --live` starts)')
    parser.add_argument('--domain-id', type=int, required=True)
    parser.add_argument('--namespace', default='')
    parser.add_argument('--port', type=int, default=DEFAULT_PORT)
    parser.add_argument('--address', default='127.0.0.1')
    parser.add_argument('--window', type=float, default=DEFAULT_WINDOW)
    args = parser.parse_args(argv)
    if not port_is_free(args.address, args.port):
        print(f'scope: error: port {args.port} on {args.address} is in use', file=sys.stderr, flush=True)
        return 2
    return run_scope(domain_id=args.domain_id, namespace=args.namespace, port=args.port, address=args.address,
                     window=args.window, on_ready=lambda url: print(f'scope: ready {url}', flush=True))


if __name__ == '__main__':
    sys.exit(main())


class LiveScope:
    """The scope as a child process beside a graph (`flexcart run --live`).

    start() returns once the page listens and the scope node is subscribed (`scope: ready URL`);
    stop() ends it with SIGINT (then SIGTERM, SIGKILL). Its output goes to `log_path`.
    """

    READY_TIMEOUT = 30.0

    def __init__(self, *, domain_id: int, namespace: str = '', port: int = DEFAULT_PORT,
                 address: str = '127.0.0.1', window: float = DEFAULT_WINDOW, log_path=None):
        self.argv = [sys.executable, '-m', 'flexcart_tools.scope.server', '--domain-id', str(domain_id),
                     '--namespace', namespace, '--port', str(port), '--address', address,
                     '--window', str(window)]
        self.log_path = log_path
        self.popen = None
        self.url = None

    def start(self) -> str:
        import subprocess
        import threading
        from ..graph import rosenv
        from flexcart_core.errors import FlexcartError
        log = open(self.log_path, 'w') if self.log_path else subprocess.DEVNULL
        # The scope stops when this process dies, even by SIGKILL (serve()).
        from flexcart_runtime.node_entry import stopping_with_this_process
        env = stopping_with_this_process(rosenv.child_environment(PYTHONUNBUFFERED='1'))
        self.popen = subprocess.Popen(self.argv, env=env,
                                      stdout=subprocess.PIPE, stderr=log, text=True, start_new_session=True)
        got = threading.Event()

        def pump():
            for line in self.popen.stdout:
                if line.startswith('scope: ready '):
                    self.url = line.split(maxsplit=2)[2].strip()
                    got.set()
                if log is not subprocess.DEVNULL:
                    log.write(line)
                    log.flush()
        threading.Thread(target=pump, daemon=True).start()
        t0 = time.monotonic()
        while not got.wait(0.1):
            if self.popen.poll() is not None or time.monotonic() - t0 > self.READY_TIMEOUT:
                self.stop()
                raise FlexcartError(f'the live scope did not start (see {self.log_path})')
        return self.url

    def stop(self) -> int | None:
        import subprocess
        if self.popen is None:
            return None
        for sig, timeout in ((signal.SIGINT, 5.0), (signal.SIGTERM, 3.0), (signal.SIGKILL, 5.0)):
            if self.popen.poll() is not None:
                break
            self.popen.send_signal(sig)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                continue
        return self.popen.wait()
