"""Headless Chromium on the scope page (selenium): the browser test, the benchmark, the README shot.

Debian's `chromium` and `chromedriver` (scripts/setup.sh installs them); selenium is pointed at
/usr/bin/chromedriver so that its driver manager never looks anything up on the network.
Bokeh renders its widgets inside shadow roots: `find(css)` searches through them.
"""
from __future__ import annotations

import os
import shutil

CHROMIUM = os.environ.get('FLEXCART_CHROMIUM', '/usr/bin/chromium')
CHROMEDRIVER = os.environ.get('FLEXCART_CHROMEDRIVER', '/usr/bin/chromedriver')

# document.querySelector through open shadow roots (Bokeh 3 puts every widget in one).
_DEEP_FIND = """
function deep(root, sel) {
  const hit = root.querySelector(sel);
  if (hit) return hit;
  for (const el of root.querySelectorAll('*')) {
    if (el.shadowRoot) { const f = deep(el.shadowRoot, sel); if (f) return f; }
  }
  return null;
}
let node = document;
for (const sel of arguments[0]) {
  node = deep(node.shadowRoot || node, sel);
  if (!node) return null;
}
return node;
"""


def available() -> str | None:
    """None when chromium and chromedriver are there, else what is missing."""
    for path in (CHROMIUM, CHROMEDRIVER):
        if not (os.access(path, os.X_OK) or shutil.which(path)):
            return f'{path} not found (scripts/setup.sh installs chromium and chromium-driver)'
    return None


class Page:
    """One headless Chromium window on `url`. Use as a context manager (quits the browser)."""

    def __init__(self, url: str, *, width: int = 1400, height: int = 900, nice: int = 0):
        os.environ.setdefault('SE_OFFLINE', 'true')   # selenium manager: never go online
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
        opts = webdriver.ChromeOptions()
        opts.binary_location = CHROMIUM
        for arg in ('--headless=new', '--no-sandbox', '--disable-gpu', '--disable-dev-shm-usage',
                    f'--window-size={width},{height}', '--no-first-run', '--disable-extensions',
                    '--disable-background-networking', '--disable-sync', '--disable-component-update'):
            opts.add_argument(arg)
        self.driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
        if nice:
            self.renice(nice)
        self.driver.set_page_load_timeout(30)
        self.driver.get(url)

    def renice(self, nice: int) -> None:
        """Lower the priority of chromedriver and every Chromium process it started."""
        import psutil
        try:
            root = psutil.Process(self.driver.service.process.pid)
            for p in [root] + root.children(recursive=True):
                p.nice(max(p.nice(), nice))
        except psutil.Error:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        if self.driver is not None:
            self.driver.quit()
            self.driver = None

    def js(self, code: str, *args):
        return self.driver.execute_script(code, *args)

    def ready(self) -> bool:
        """The Bokeh document of the page is there (its models can be read)."""
        return bool(self.js("return !!(window.Bokeh && Bokeh.documents && Bokeh.documents.length && "
                            "Bokeh.documents[0].get_model_by_name('positions'))"))

    def model(self, name: str, attr: str):
        return self.js(f"const m = Bokeh.documents[0].get_model_by_name({name!r}); return m ? m[{attr!r}] : null")

    def column(self, source: str, key: str) -> list:
        return self.js(f"const m = Bokeh.documents[0].get_model_by_name({source!r}); "
                       f"return m ? Array.from(m.data[{key!r}]) : []")

    def find(self, *selectors: str):
        """The element at the end of a chain of CSS selectors, each searched through shadow roots."""
        return self.js(_DEEP_FIND, list(selectors))

    def type_and_click(self, name: str, text: str) -> None:
        """Type `text` into the control `name` (kp, kd, setpoint) and press its button, as a user does."""
        box = self.find(f'.fc-{name}-input', 'input')
        if box is None:
            raise LookupError(f'no input for {name} on the page')
        box.clear()
        box.send_keys(text + '\n')     # Enter: the input's value goes to the server first
        button = self.find(f'.fc-{name}-button', 'button')
        if button is None:
            raise LookupError(f'no button for {name} on the page')
        button.click()

    def stats(self) -> dict:
        """{'updates': stream updates so far, 'lags': ages (s) of the newest point at each update}."""
        return self.js("return window.flexcartScope || {updates: 0, lags: []}")

    def screenshot(self, path) -> None:
        self.driver.save_screenshot(str(path))
