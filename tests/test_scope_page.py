"""The scope page's updates (issue 12): what each update sends is what the middleware held at
that moment, not what a periodic take had moved over up to TAKE_PERIOD earlier.

A Bokeh Document and the page object, without a server or a browser; the ROS node is a stand-in
whose take() delivers the samples "queued in the middleware" into the ScopeData, as
ScopeNode.take does."""
from bokeh.document import Document

from flexcart_tools.scope.data import ScopeData
from flexcart_tools.scope.server import ScopePage


class QueuedSamples:
    """Stands in for ScopeNode: samples wait in `queued` until take() moves them into `data`."""
    controller_name = 'flexcart_pd_controller'

    def __init__(self, data):
        self.data, self.queued = data, []

    def take(self):
        for k in self.queued:
            self.data.on_encoder(k, 1000.0 + k / 1000.0, [k, 2 * k])
        self.queued = []

    def snapshot(self):
        return {}, None, {}

    def set_parameter(self, name, value, done):
        done(False, 'not in this test')


def test_each_page_update_sends_the_samples_queued_at_that_moment():
    data = ScopeData(period=0.01)
    node = QueuedSamples(data)
    page = ScopePage(Document(), node, data, window=10.0, title='test')
    node.queued = list(range(0, 31))             # 30 ms of samples before the page is shown
    page.show()
    assert page.pos_src.data['t'][-1] == 0.03    # one point per 10 ms, the newest at sample 30
    node.queued = list(range(31, 61))
    page.update()                                # no periodic take ran in between
    t = page.pos_src.data['t']
    assert t[-1] == 0.06 and t[-4:] == [0.03, 0.04, 0.05, 0.06]
    # positions as the counts say: passive cart = counts[-1] * 2.275e-5 m
    assert abs(page.pos_src.data['passive'][-1] - 120 * 2.275e-5) < 1e-15


def test_the_scope_server_turns_nagle_off_on_its_websockets_before_the_page_opens():
    """With Nagle's algorithm on, a page update's later websocket frames waited for the
    browser's delayed ACK (server-to-page transit p50 28 ms; 2 ms without, bench/bench_scope.py)."""
    from bokeh.server.views.ws import WSHandler
    from flexcart_tools.scope.server import nodelay_first, websockets_without_nagle

    calls = []

    class Handler:
        def set_nodelay(self, value):
            calls.append(('nodelay', value))

    def opened(self):
        calls.append(('open',))
    nodelay_first(opened)(Handler())
    assert calls == [('nodelay', True), ('open',)]
    websockets_without_nagle()
    websockets_without_nagle()                   # once: not wrapped twice
    assert WSHandler.open.without_nagle
    assert not getattr(WSHandler.open.__closure__[0].cell_contents, 'without_nagle', False)


def test_a_window_a_page_sends_is_checked_and_stays_that_page_s():
    """Any websocket client can set the window spinner's model: NaN made every later update of the
    page fail ("cannot convert float NaN to integer"), and the window was the scope's, shared by
    every page, so one tab at 1 s emptied the notes of a tab at 10 s."""
    data = ScopeData(period=0.01)
    node = QueuedSamples(data)
    pages = [ScopePage(Document(), node, data, window=10.0, title='a'), ScopePage(Document(), node, data, window=10.0, title='b')]
    for page in pages:
        page.show()
    spinner = pages[0].doc.get_model_by_name('window')
    for bad in (float('nan'), float('inf'), -5.0):
        spinner.value = bad
        assert pages[0].state['window'] == (1.0 if bad == -5.0 else 10.0) and spinner.value == pages[0].state['window']
        spinner.value = 10.0
    node.queued = list(range(0, 31))
    pages[0].update()                              # raised ValueError after the NaN
    assert pages[0].pos_src.data['t'][-1] == 0.03
    data.on_state(30, 1000.03, 5.0, 5.0, 0.1, False)          # a saturated sample at t = 0.03 s
    node.queued = list(range(31, 2001))            # 2 s on
    pages[1].doc.get_model_by_name('window').value = 1.0
    for page in pages:
        page.update()
    assert [len(data.notes(p.state['window'])) for p in pages] == [1, 0]
