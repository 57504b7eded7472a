"""A real headless Chromium (the system's, /usr/bin/chromium) driven by Selenium and its chromedriver.

Nothing is downloaded: the browser and the driver are the Debian packages ``chromium`` and
``chromium-driver``, named by path (Selenium's driver manager is never asked), and the browser
may reach only 127.0.0.1 (every other host name resolves to nothing), so a page that needed a
CDN would not render.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--window-size=1300,1250",
         "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1")

#: Text of an element and of every shadow root below it (Bokeh renders its models in shadow DOM).
DEEP_TEXT_JS = """
function deep(node) {
  let out = "";
  if (node.shadowRoot) out += deep(node.shadowRoot);
  for (const child of node.childNodes) {
    if (child.nodeType === Node.TEXT_NODE) out += child.textContent + " ";
    else if (child.nodeType === Node.ELEMENT_NODE || child.nodeType === Node.DOCUMENT_FRAGMENT_NODE) out += deep(child);
  }
  return out;
}
return deep(document.body);
"""


def missing() -> str | None:
    """Why the browser cannot run here (None: it can)."""
    for path in (CHROMIUM, CHROMEDRIVER):
        if not Path(path).is_file():
            return f"{path} is missing (apt-get install -y chromium chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "the selenium package is missing (pip install -e '.[test]')"
    return None


#: The newest model of a name (a new run rebuilds the panels; the old models may linger a while).
FIND_JS = """
const d = window.Bokeh && Bokeh.documents && Bokeh.documents[0];
const named = d ? [...d._all_models.values()].filter((m) => m.name === arguments[0]) : [];
const m = named.length ? named[named.length - 1] : null;
"""


class Browser:
    """One headless Chromium with a fresh profile; close() removes it."""

    def __init__(self) -> None:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        self._profile = tempfile.mkdtemp(prefix="prex-monitor-chromium-")
        options = webdriver.ChromeOptions()
        options.binary_location = CHROMIUM
        for flag in FLAGS:
            options.add_argument(flag)
        options.add_argument(f"--user-data-dir={self._profile}")
        try:
            self.driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
        except BaseException:
            shutil.rmtree(self._profile, ignore_errors=True)
            raise
        self.driver.set_page_load_timeout(180)
        self.driver.set_script_timeout(120)  # a deadlock guard: the machine may be loaded

    def open(self, url: str) -> None:
        self.driver.get(url)

    def model(self, name: str, attribute: str):
        """An attribute of the named Bokeh model as the browser holds it (None: no document or model yet)."""
        return self.driver.execute_script(FIND_JS + "return m ? m[arguments[1]] : null;", name, attribute)

    def column_lengths(self, source: str) -> dict | None:
        """Length of each column of the named ColumnDataSource in the browser."""
        return self.driver.execute_script(
            FIND_JS + "if (!m) return null; const out = {};"
            "for (const [k, v] of m.data.entries ? m.data.entries() : Object.entries(m.data)) out[k] = v.length;"
            "return out;", source)

    def column(self, source: str, name: str) -> list | None:
        """One column of the named ColumnDataSource in the browser, as a list."""
        return self.driver.execute_script(
            FIND_JS + "if (!m) return null; const c = m.data.get ? m.data.get(arguments[1]) : m.data[arguments[1]];"
            "return c ? Array.from(c) : null;", source, name)

    def text(self) -> str:
        """The page's rendered text, shadow roots included."""
        return self.driver.execute_script(DEEP_TEXT_JS)

    def screenshot(self, path: str | Path) -> None:
        self.driver.save_screenshot(str(path))

    def close(self) -> None:
        try:
            self.driver.quit()
        finally:
            shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
