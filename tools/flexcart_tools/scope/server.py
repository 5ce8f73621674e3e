"""The web side of `flexcart scope`: one Bokeh server page, every asset served by it.

`serve(...)` runs a Bokeh server (tornado, websockets) on `address:port` with one page at `/`.
BokehJS comes from the bokeh wheel and is served by the server itself (`/static/...`): nothing
is loaded from the network, so the page works offline. Each open page gets the decimated
points from `ScopeData` every UPDATE_PERIOD (its own cursor, so two tabs both see everything)
and streams them into its plots (`ColumnDataSource.stream` with a rollover of the window).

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

from .data import ELECTRIC_COLUMNS, POSITION_COLUMNS, ScopeData, format_step_info

UPDATE_PERIOD_MS = int(os.environ.get('FLEXCART_SCOPE_UPDATE_MS', 40))       # page updates: 25 a second
INFO_EVERY = 5              # stepinfo, notes, parameters: every 5th update (5 a second)
STATUS_EVERY = 5            # the status line (run time, sample age): every 5th of those (1 a second)
POINT_PERIOD = float(os.environ.get('FLEXCART_SCOPE_POINT_PERIOD', 0.01))  # s of run time per point (100/s a trace)
DEFAULT_PORT = 5006
SCOPE_NICE = 10             # the scope process runs at this niceness (the graph at 0)
DEFAULT_WINDOW = 10.0
WINDOW_RANGE = (1.0, 60.0)
ANSWER_TIMEOUT_S = 5.0      # s before the page says a parameter call got no answer

# Counts the page's stream updates and the age of the newest point (realtime stamps are the
# system clock): window.flexcartScope, read by the browser test and the benchmark.
_COUNT_JS = """
const s = window.flexcartScope || (window.flexcartScope = {updates: 0, lags: [], transit: []});
s.updates += 1;
const w = source.data['wall'], sent = source.data['sent'];
if (w.length) {
  const now = Date.now() / 1000;
  s.lags.push(now - w[w.length - 1]);
  s.transit.push(now - sent[sent.length - 1]);
  if (s.lags.length > 2000) { s.lags.shift(); s.transit.shift(); }
}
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
{% endblock %}''')


def _fmt(v) -> str:
    if isinstance(v, float):
        return f'{v:g}' if math.isfinite(v) else str(v)
    return '—' if v is None else html.escape(str(v))


def make_app(node, data: ScopeData, *, window: float = DEFAULT_WINDOW, title: str = 'flexcart scope'):
    """The Bokeh application function (one document per page) for `node` and `data`."""
    from bokeh.layouts import column, row
    from bokeh.models import (Button, ColumnDataSource, CustomJS, DataRange1d, Div, Range1d, Span, Spinner,
                              TextInput)
    from bokeh.plotting import figure

    def modify(doc):
        state = {'cursor': {'positions': 0, 'electric': 0}, 'ticks': 0, 'resets': data.resets,
                 'window': float(window)}
        pos_cols = POSITION_COLUMNS + ('sent',)
        pos_src = ColumnDataSource({k: [] for k in pos_cols}, name='positions')
        el_src = ColumnDataSource({k: [] for k in ELECTRIC_COLUMNS}, name='electric')
        pos_src.js_on_change('streaming', CustomJS(args={'source': pos_src}, code=_COUNT_JS))
        x_range = DataRange1d(follow='end', follow_interval=state['window'], range_padding=0)
        tools = 'pan,box_zoom,reset,save'

        def fig(ylabel, height, **kw):
            f = figure(height=height, sizing_mode='stretch_width', x_range=x_range, tools=tools,
                       x_axis_label='run time (s)', y_axis_label=ylabel, output_backend='canvas', **kw)
            f.toolbar.logo = None
            return f

        def legend(f):
            # Beside the plot, not over the newest data (which is always at the right edge).
            leg = f.legend[0]
            leg.location = 'top_left'
            leg.label_width = 20
            leg.padding = 4
            f.add_layout(leg, 'right')

        f_pos = fig('position (m, from start-up)', 260, title='cart positions (encoder)',
                    y_range=DataRange1d(min_interval=0.004, range_padding=0.15))
        f_pos.line('t', 'setpoint', source=pos_src, color='#888888', line_dash='dashed', line_width=2,
                   legend_label='setpoint')
        f_pos.line('t', 'active', source=pos_src, color='#1f77b4', line_width=2, legend_label='active cart')
        f_pos.line('t', 'passive', source=pos_src, color='#d62728', line_width=2, legend_label='passive cart')
        legend(f_pos)
        vlim = data.limits.voltage_limit
        f_v = fig('voltage (V)', 210, title=f'commanded and motor voltage (±{vlim:g} V limits)',
                  y_range=Range1d(-1.15 * vlim, 1.15 * vlim))
        f_v.line('t', 'commanded', source=el_src, color='#2ca02c', line_width=4, alpha=0.6, legend_label='commanded')
        f_v.line('t', 'voltage', source=el_src, color='#9467bd', line_width=1.5, legend_label='motor')
        for loc in (vlim, -vlim):
            f_v.add_layout(Span(location=loc, dimension='width', line_color='#d62728', line_dash='dashed'))
        legend(f_v)
        ilim = data.limits.max_current
        f_i = fig('current (A)', 190, title=f'motor current ({ilim:g} A recommended maximum)',
                  y_range=DataRange1d(min_interval=2.4 * ilim, range_padding=0.1))
        f_i.line('t', 'current', source=el_src, color='#ff7f0e', line_width=2, legend_label='current')
        for loc in (ilim, -ilim):
            f_i.add_layout(Span(location=loc, dimension='width', line_color='#d62728', line_dash='dashed'))
        legend(f_i)

        header = Div(text=f'<b>{html.escape(title)}</b>', name='header')
        # Every text has a fixed size and is assigned only when it changed: a Div that changes
        # makes BokehJS lay its root out again (measured: with the texts in the plots' root,
        # rewritten 5 times a second, the page's lag went from ~60 ms to ~370 ms).
        status = Div(text='waiting for the graph…', name='status', width=1000, height=20)
        notes = Div(text='', name='notes', styles={'color': '#b00000', 'font-weight': 'bold'}, width=340,
                    height=70)
        stepinfo = Div(text='', name='stepinfo', width=340, height=150)
        params_div = Div(text='', name='params', width=340, height=160)

        def control(name, label, button_label):
            box = TextInput(title=label, name=f'{name}_input', css_classes=[f'fc-{name}-input'], width=150)
            button = Button(label=button_label, name=f'{name}_button', css_classes=[f'fc-{name}-button'],
                            width=110, button_type='primary')
            actual = Div(text='', name=f'{name}_actual', css_classes=[f'fc-{name}-actual'], width=320, height=18)
            answer = Div(text='', name=f'{name}_status', css_classes=[f'fc-{name}-status'], width=320, height=36)

            def apply(*_):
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
                    doc.add_next_tick_callback(lambda: put(answer, msg))
                node.set_parameter(name, value, done)
                asking = answer.text

                def no_answer():
                    if answer.text == asking:
                        put(answer, '<span style="color:#b00000">no answer from the controller within '
                                    f'{ANSWER_TIMEOUT_S:g} s</span>')
                doc.add_timeout_callback(no_answer, int(ANSWER_TIMEOUT_S * 1000))
            button.on_click(apply)
            return column(row(box, button), actual, answer), actual

        kp_box, kp_actual = control('kp', 'Kp (V/m)', 'set Kp')
        kd_box, kd_actual = control('kd', 'Kd (V·s/m)', 'set Kd')
        sp_box, sp_actual = control('setpoint', 'setpoint (m, from start-up)', 'step')
        win = Spinner(title='window (s)', low=WINDOW_RANGE[0], high=WINDOW_RANGE[1], step=1,
                      value=state['window'], name='window', width=100)

        def on_window(attr, old, new):
            if new is None:
                return
            w = min(max(float(new), WINDOW_RANGE[0]), WINDOW_RANGE[1])
            state['window'] = w
            x_range.follow_interval = w
            data.window = w
        win.on_change('value', on_window)

        def rollover() -> int:
            return int(state['window'] / POINT_PERIOD * 1.1) + 10

        def update():
            # One websocket message per update: the streams (and the 5 Hz text) combined.
            doc.hold('combine')
            try:
                _update()
            finally:
                doc.unhold()

        def _update():
            if data.resets != state['resets']:        # a new plant run: start the traces again
                state['resets'] = data.resets
                pos_src.data = {k: [] for k in pos_cols}
                el_src.data = {k: [] for k in ELECTRIC_COLUMNS}
            for kind, src in (('positions', pos_src), ('electric', el_src)):
                cols, state['cursor'][kind] = data.points_since(kind, state['cursor'][kind])
                if cols['t']:
                    if kind == 'positions':     # when the server sent it (the page's lag split)
                        cols['sent'] = [time.time()] * len(cols['t'])
                    src.stream(cols, rollover=rollover())
            state['ticks'] += 1
            if state['ticks'] % INFO_EVERY == 1:
                refresh()

        def put(div, text):
            if div.text != text:
                div.text = text

        def refresh():
            info = data.step_info()
            rows = ''.join(f'<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>'
                           for k, v in format_step_info(info))
            put(stepinfo, f'<b>latest step (passive cart)</b><table>{rows}</table>')
            put(notes, '<br>'.join(html.escape(n) for n in data.notes()))
            ctl, seen, plant = node.snapshot()
            age = time.monotonic() - seen if seen is not None else None
            lag = time.time() - data.latest_wall if math.isfinite(data.latest_wall) else math.nan
            state['refreshes'] = state.get('refreshes', 0) + 1
            text = (f'controller {node.controller_name}: '
                           + ('not found' if age is None else ('up' if age < 3.0 else f'silent for {age:.0f} s'))
                           + f' · plant: {plant.get("mode", "?")}, {_fmt(plant.get("rate"))} Hz'
                           + f' · run time {max(data.latest_t, 0.0):.2f} s'
                           + (f' · newest sample {1000 * lag:.0f} ms old' if 0 <= lag < 10 else '')
                           + f' · page updates {1000 // UPDATE_PERIOD_MS}/s')
            if state['refreshes'] % STATUS_EVERY == 1:
                put(status, text)
            for actual, key in ((kp_actual, 'kp'), (kd_actual, 'kd'), (sp_actual, 'setpoint')):
                put(actual, f'controller has: {key} = <b>{_fmt(ctl.get(key))}</b>')
            fixed = ('tau', 'pd_form', 'derivative_on', 'prefilter_tau', 'rate_limit', 'rate', 'voltage_limit', 'mode')
            put(params_div, '<b>fixed at the controller\'s start-up</b> (read back)<br>'
                               + '<br>'.join(f'{k} = {_fmt(ctl.get(k))}' for k in fixed))

        # Three roots, placed by the page template: a Div that changes makes BokehJS lay its
        # root out again, and the plots must not be part of that.
        doc.add_root(column(header, status, name='top', sizing_mode='stretch_width'))
        doc.add_root(column(f_pos, f_v, f_i, name='plots', sizing_mode='stretch_width'))
        doc.add_root(column(kp_box, kd_box, sp_box, win, stepinfo, notes, params_div, name='controls', width=360))
        doc.template = _page_template()
        doc.title = title
        update()
        refresh()
        doc.add_periodic_callback(update, UPDATE_PERIOD_MS)

    return modify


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
    import socket
    with socket.socket(socket.AF_INET6 if ':' in address else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((address, port))
        except OSError:
            return False
    return True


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
        self.popen = subprocess.Popen(self.argv, env=rosenv.child_environment(PYTHONUNBUFFERED='1'),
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
