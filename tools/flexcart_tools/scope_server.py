"""The web side of `flexcart scope`: one Bokeh server page, every asset served by it.

`serve(...)` runs a Bokeh server (tornado, websockets) on `address:port` with one page at `/`.
BokehJS comes from the bokeh wheel and is served by the server itself (`/static/...`): nothing
is loaded from the network, so the page works offline. Each open page gets the decimated
points from `ScopeData` every UPDATE_PERIOD (its own cursor, so two tabs both see everything)
and streams them into its plots (`ColumnDataSource.stream` with a rollover of the window).

Controls call the controller's parameter services through `ScopeNode.set_parameter`; the
answer (accepted, or the node's reason for refusing) and the parameters read back from the
node afterwards are what the page shows, never the typed text.

Also `python -m flexcart_tools.scope_server --domain-id N ...`: what `flexcart run --live`
starts beside the graph (prints `scope: ready URL` once it listens and is subscribed).
"""
from __future__ import annotations

import argparse
import html
import math
import signal
import sys
import time

from .scope_data import ELECTRIC_COLUMNS, POSITION_COLUMNS, ScopeData, format_step_info

UPDATE_PERIOD_MS = 40       # page updates: 25 a second
INFO_EVERY = 5              # stepinfo, notes, parameters: every 5th update (5 a second)
POINT_PERIOD = 0.01         # s of run time per decimated point (100 points a second per trace)
DEFAULT_PORT = 5006
DEFAULT_WINDOW = 10.0
WINDOW_RANGE = (1.0, 60.0)

# Counts the page's stream updates and the age of the newest point (realtime stamps are the
# system clock): window.flexcartScope, read by the browser test and the benchmark.
_COUNT_JS = """
const s = window.flexcartScope || (window.flexcartScope = {updates: 0, lags: []});
s.updates += 1;
const w = source.data['wall'];
if (w.length) {
  s.lags.push(Date.now() / 1000 - w[w.length - 1]);
  if (s.lags.length > 2000) s.lags.shift();
}
"""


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
        pos_src = ColumnDataSource({k: [] for k in POSITION_COLUMNS}, name='positions')
        el_src = ColumnDataSource({k: [] for k in ELECTRIC_COLUMNS}, name='electric')
        pos_src.js_on_change('streaming', CustomJS(args={'source': pos_src}, code=_COUNT_JS))
        x_range = DataRange1d(follow='end', follow_interval=state['window'], range_padding=0)
        tools = 'pan,box_zoom,reset,save'

        def fig(ylabel, height, **kw):
            f = figure(height=height, sizing_mode='stretch_width', x_range=x_range, tools=tools,
                       x_axis_label='run time (s)', y_axis_label=ylabel, output_backend='canvas', **kw)
            f.toolbar.logo = None
            return f

        f_pos = fig('position (m, from start-up)', 260, title='cart positions (encoder)')
        f_pos.line('t', 'setpoint', source=pos_src, color='#888888', line_dash='dashed', line_width=2,
                   legend_label='setpoint')
        f_pos.line('t', 'active', source=pos_src, color='#1f77b4', line_width=2, legend_label='active cart')
        f_pos.line('t', 'passive', source=pos_src, color='#d62728', line_width=2, legend_label='passive cart')
        f_pos.legend.location = 'top_left'
        vlim = data.limits.voltage_limit
        f_v = fig('voltage (V)', 210, title=f'commanded and motor voltage (±{vlim:g} V limits)',
                  y_range=Range1d(-1.15 * vlim, 1.15 * vlim))
        f_v.line('t', 'commanded', source=el_src, color='#2ca02c', line_width=2, legend_label='commanded')
        f_v.line('t', 'voltage', source=el_src, color='#9467bd', line_width=1.5, legend_label='motor')
        for loc in (vlim, -vlim):
            f_v.add_layout(Span(location=loc, dimension='width', line_color='#d62728', line_dash='dashed'))
        f_v.legend.location = 'top_left'
        ilim = data.limits.max_current
        f_i = fig('current (A)', 190, title=f'motor current ({ilim:g} A recommended maximum)')
        f_i.line('t', 'current', source=el_src, color='#ff7f0e', line_width=2, legend_label='current')
        for loc in (ilim, -ilim):
            f_i.add_layout(Span(location=loc, dimension='width', line_color='#d62728', line_dash='dashed'))
        f_i.legend.location = 'top_left'

        header = Div(text=f'<b>{html.escape(title)}</b>', name='header')
        status = Div(text='waiting for the graph…', name='status')
        notes = Div(text='', name='notes', styles={'color': '#b00000', 'font-weight': 'bold'})
        stepinfo = Div(text='', name='stepinfo', width=340)
        params_div = Div(text='', name='params', width=340)

        def control(name, label, button_label):
            box = TextInput(title=label, name=f'{name}_input', css_classes=[f'fc-{name}-input'], width=150)
            button = Button(label=button_label, name=f'{name}_button', css_classes=[f'fc-{name}-button'],
                            width=110, button_type='primary')
            actual = Div(text='', name=f'{name}_actual', css_classes=[f'fc-{name}-actual'], width=320)
            answer = Div(text='', name=f'{name}_status', css_classes=[f'fc-{name}-status'], width=320)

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
                    doc.add_next_tick_callback(lambda: setattr(answer, 'text', msg))
                node.set_parameter(name, value, done)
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
            if data.resets != state['resets']:        # a new plant run: start the traces again
                state['resets'] = data.resets
                pos_src.data = {k: [] for k in POSITION_COLUMNS}
                el_src.data = {k: [] for k in ELECTRIC_COLUMNS}
            for kind, src in (('positions', pos_src), ('electric', el_src)):
                cols, state['cursor'][kind] = data.points_since(kind, state['cursor'][kind])
                if cols['t']:
                    src.stream(cols, rollover=rollover())
            state['ticks'] += 1
            if state['ticks'] % INFO_EVERY == 1:
                refresh()

        def refresh():
            info = data.step_info()
            rows = ''.join(f'<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>'
                           for k, v in format_step_info(info))
            stepinfo.text = f'<b>latest step (passive cart)</b><table>{rows}</table>'
            found = data.notes()
            notes.text = '<br>'.join(html.escape(n) for n in found)
            ctl, seen, plant = node.snapshot()
            age = time.monotonic() - seen if seen is not None else None
            lag = time.time() - data.latest_wall if math.isfinite(data.latest_wall) else math.nan
            status.text = (f'controller {node.controller_name}: '
                           + ('not found' if age is None else ('up' if age < 3.0 else f'silent for {age:.0f} s'))
                           + f' · plant: {plant.get("mode", "?")}, {_fmt(plant.get("rate"))} Hz'
                           + f' · run time {max(data.latest_t, 0.0):.2f} s'
                           + (f' · newest sample {1000 * lag:.0f} ms old' if 0 <= lag < 10 else '')
                           + f' · page updates {1000 // UPDATE_PERIOD_MS}/s')
            for actual, key in ((kp_actual, 'kp'), (kd_actual, 'kd'), (sp_actual, 'setpoint')):
                actual.text = f'controller has: {key} = <b>{_fmt(ctl.get(key))}</b>'
            fixed = ('tau', 'pd_form', 'derivative_on', 'prefilter_tau', 'rate_limit', 'rate', 'voltage_limit', 'mode')
            params_div.text = ('<b>fixed at the controller\'s start-up</b> (read back)<br>'
                               + '<br>'.join(f'{k} = {_fmt(ctl.get(k))}' for k in fixed))

        controls = column(kp_box, kd_box, sp_box, win, stepinfo, notes, params_div, width=360)
        doc.add_root(column(header, status, row(column(f_pos, f_v, f_i, sizing_mode='stretch_width'), controls,
                                                sizing_mode='stretch_width'), sizing_mode='stretch_width'))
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
        for s, h in old.items():
            signal.signal(s, h)
        server.stop()


def run_scope(*, domain_id: int, namespace: str = '', port: int = DEFAULT_PORT, address: str = '127.0.0.1',
              window: float = DEFAULT_WINDOW, on_ready=None) -> int:
    """Attach to the graph on `domain_id`/`namespace` and serve the page until interrupted."""
    from .scope_node import RosThread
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
    parser = argparse.ArgumentParser(prog='python -m flexcart_tools.scope_server',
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
