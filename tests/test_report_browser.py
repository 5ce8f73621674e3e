"""The HTML report read in a real browser: headless Chromium driven through chromedriver's
WebDriver protocol (plain HTTP on 127.0.0.1, no client library). Skipped when Debian's chromium
and chromium-driver are not installed (scripts/setup.sh installs them)."""
import base64
import json
import shutil
import socket
import subprocess
import time
import urllib.request

import pytest

from flexcart_tools import cli, report

pytestmark = pytest.mark.skipif(not (shutil.which('chromium') and shutil.which('chromedriver')),
                                reason='needs chromium and chromedriver (Debian: chromium, chromium-driver)')

# No traffic leaves the machine: every host name resolves to nothing, background services are off.
CHROMIUM_ARGS = ['--headless=new', '--no-sandbox', '--disable-gpu', '--disable-dev-shm-usage',
                 '--disable-background-networking', '--disable-component-update', '--disable-sync',
                 '--no-first-run', '--no-default-browser-check', '--disable-extensions',
                 '--host-resolver-rules=MAP * ~NOTFOUND', '--window-size=1280,900']


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


class Browser:
    """A chromedriver process and one session; `call` is one WebDriver command."""

    def __init__(self):
        self.port = _free_port()
        self.proc = subprocess.Popen(['chromedriver', f'--port={self.port}', '--allowed-ips=127.0.0.1'],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 30
        while True:
            try:
                if self._request('GET', '/status')['value']['ready']:
                    break
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError('chromedriver did not become ready')
            time.sleep(0.2)
        caps = {'browserName': 'chrome', 'goog:loggingPrefs': {'performance': 'ALL'},
                'goog:chromeOptions': {'binary': shutil.which('chromium'), 'args': CHROMIUM_ARGS}}
        self.session = self._request('POST', '/session', {'capabilities': {'alwaysMatch': caps}})['value']['sessionId']

    def _request(self, method, path, body=None):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(f'http://127.0.0.1:{self.port}{path}', data=data, method=method,
                                     headers={'Content-Type': 'application/json'})
        with urllib.request.urlopen(req, timeout=120) as resp:
            return json.loads(resp.read())

    def call(self, method, path, body=None):
        return self._request(method, f'/session/{self.session}{path}', body)['value']

    def close(self):
        try:
            self._request('DELETE', f'/session/{self.session}')
        finally:
            self.proc.terminate()
            self.proc.wait(timeout=20)


LOADED = "return document.readyState === 'complete' && [...document.images].every(i => i.complete);"


def wait_until_loaded(browser, bound: float = 60.0) -> None:
    """Until the page is parsed and every image decoded (bounded: a wait, not a speed check).
    Chromedriver's navigation returned before a 1.6 MB page of inline images was parsed in two
    runs on a loaded machine: the script then saw 7 and 9 of its 14 images."""
    deadline = time.monotonic() + bound
    while not browser.call('POST', '/execute/sync', {'script': LOADED, 'args': []}):
        assert time.monotonic() < deadline, f'the page did not finish loading within {bound:g} s'
        time.sleep(0.1)


@pytest.fixture(scope='module')
def browser():
    b = Browser()
    yield b
    b.close()


PAGE_FACTS = """
const counts = {};
for (const el of document.querySelectorAll('.count')) {
  const sec = el.closest('section').id;
  (counts[sec] = counts[sec] || {})[el.dataset.key] = el.textContent;
}
const maths = [...document.getElementsByTagName('math')];
const fracs = [...document.getElementsByTagName('mfrac')].slice(0, 20);
const imgs = [...document.images];
return {counts: counts, math: maths.length, mathml_ns: maths.every(m => m.namespaceURI === 'http://www.w3.org/1998/Math/MathML'),
        frac_heights: fracs.map(f => f.getBoundingClientRect().height),
        images: imgs.length, images_loaded: imgs.filter(i => i.complete && i.naturalWidth > 0).length,
        scripts: document.scripts.length, title: document.title};
"""


@pytest.mark.parametrize('plant', ['derived', 'seed'])
def test_report_in_chromium_loads_offline_with_mathml_and_the_counts_of_flexcart_scan(plant, browser, tmp_path,
                                                                                     capsys):
    out = tmp_path / 'report'
    assert cli.main(['report', '--out', str(out), '--plant', plant]) == 0
    assert cli.main(['scan', '--json', '--no-figures', '--plant', plant, '--out', str(tmp_path / 'scan')]) == 0
    ref = json.loads(capsys.readouterr().out.split('\n', 1)[1])      # after the report's "wrote ..." line
    page = (out / report.REPORT_NAME).resolve()
    browser.call('POST', '/se/log', {'type': 'performance'})       # drop what came before
    browser.call('POST', '/url', {'url': page.as_uri()})
    wait_until_loaded(browser)
    facts = browser.call('POST', '/execute/sync', {'script': PAGE_FACTS, 'args': []})
    log = browser.call('POST', '/se/log', {'type': 'performance'})
    urls = [m['params']['request']['url'] for m in (json.loads(e['message'])['message'] for e in log)
            if m['method'] == 'Network.requestWillBeSent']
    assert urls and urls[0] == page.as_uri()
    external = [u for u in urls if not u.startswith(('file:', 'data:'))]
    assert external == [], external
    assert facts['title'] == 'flexcart design report' and facts['scripts'] == 0
    assert facts['images'] == facts['images_loaded'] >= 10
    # MathML present and laid out as mathematics: a fraction stacks numerator over denominator.
    assert facts['math'] >= 10 and facts['mathml_ns']
    assert facts['frac_heights'] and min(facts['frac_heights']) > 20
    # The counts the page shows are those of `flexcart scan --json`.
    c = facts['counts']
    assert int(c['p2-stability']['stable_count']) == ref['stable_count']
    assert int(c['p2-stability']['grid-points']) == ref['grid']['points'] == 401 * 201
    assert int(c['p2-feasible']['feasible_count']) == ref['feasible_count']
    assert float(c['p2-feasible']['best_kp']) == ref['best_feasible']['kp']
    assert float(c['p2-feasible']['best_kd']) == pytest.approx(ref['best_feasible']['kd'], abs=1e-12)
    shot = base64.b64decode(browser.call('GET', '/screenshot'))
    assert shot.startswith(b'\x89PNG')
