"""The documentation site as a reader sees it: every page of the built site (of the source
listings, two) opened in headless Chromium at 1280 px, driven over the Chrome DevTools Protocol
(one browser for all pages).

Each page must load every image, fit the window (no element past its right edge, no code block
or table cut behind a scroll bar), show no raw TeX (MathJax is served by the site itself, so
this holds offline), give every code block a copy button, and log no error to the console (a
script, a missing file). The CLI page shows its options as typed; a copy button, clicked, puts
its block's text on the clipboard as the page's source has it.

Chromium comes from Debian's package (``make browser``; .ci/run installs it). Without it the
tests fail in CI (``CI`` set) and are skipped elsewhere, saying why.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

WIDTH, HEIGHT = 1280, 900
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",  # without these it tries to reach the network
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--hide-scrollbars",
    f"--window-size={WIDTH},{HEIGHT}",
    "--remote-debugging-port=0",  # any free port; Chromium writes it to DevToolsActivePort
]

# What the page reports about itself once loaded and typeset (one expression, JSON back).
MEASURE = r"""
(() => {
  const width = window.innerWidth;
  const visible = (el) => {
    const s = getComputedStyle(el);
    const r = el.getBoundingClientRect();
    return s.display !== "none" && s.visibility !== "hidden" && r.width > 0 && r.height > 0;
  };
  const name = (el) => {
    const classes = typeof el.className === "string" ? el.className.trim().split(/\s+/) : [];
    return [el.tagName.toLowerCase() + (el.id ? "#" + el.id : ""), ...classes].join(".");
  };
  const images = [...document.images].filter((i) => !(i.complete && i.naturalWidth > 0))
    .map((i) => i.getAttribute("src"));
  const wide = [];
  const cut = [];
  const inside = (node) => node.parentElement?.matches("pre, svg, mjx-container");
  const elements = document.createTreeWalker(document.body, NodeFilter.SHOW_ELEMENT, {
    acceptNode: (node) => (inside(node) ? NodeFilter.FILTER_REJECT : NodeFilter.FILTER_ACCEPT),
  });  // a code block, a drawing or a formula is measured whole, not span by span
  for (let el = elements.nextNode(); el; el = elements.nextNode()) {
    if (!visible(el)) continue;
    const r = el.getBoundingClientRect();
    if (r.right > width + 1 && !el.closest("mjx-assistive-mml")) {
      wide.push(name(el) + " right " + Math.round(r.right));
    }
    const s = getComputedStyle(el);
    const scrolls = /(auto|scroll)/.test(s.overflowX) && el.scrollWidth > el.clientWidth + 1;
    if (scrolls && el.closest("article, .bd-article")) {
      cut.push(name(el) + " " + el.scrollWidth + " > " + el.clientWidth);
    }
  }
  const tex = [];
  const walker = document.createTreeWalker(document.body, NodeFilter.SHOW_TEXT);
  for (let n = walker.nextNode(); n; n = walker.nextNode()) {
    const el = n.parentElement;
    if (!el || el.closest("pre, code, kbd, script, style, textarea, mjx-assistive-mml")) continue;
    const text = n.textContent;
    if (/\\\(|\\\[|\$\$/.test(text) && visible(el)) tex.push(text.trim().slice(0, 80));
  }
  const blocks = document.querySelectorAll("div.highlight pre").length;
  const copyButtons = document.querySelectorAll("div.highlight pre + button.copybtn").length;
  const typeset = document.querySelectorAll("mjx-container").length;
  const untypeset = [...document.querySelectorAll("span.math, div.math")]
    .filter((m) => !m.querySelector("mjx-container")).length;
  return JSON.stringify({
    images, wide: wide.slice(0, 10), cut: cut.slice(0, 10), tex: tex.slice(0, 10),
    typeset, untypeset, blocks, copyButtons,
    scrollWidth: document.documentElement.scrollWidth, text: document.body.innerText,
  });
})()
"""

# Resolves once the images (lazy ones too) are in, MathJax (where the page has it) is done and
# the copy buttons (added once clipboard.js has loaded) are there, or after 10 s of waiting.
SETTLE = """
(async () => {
  const blocks = () => document.querySelectorAll("div.highlight pre").length;
  const buttons = () => document.querySelectorAll("button.copybtn").length;
  for (let waited = 0; buttons() < blocks() && waited < 10000; waited += 50) {
    await new Promise((done) => setTimeout(done, 50));
  }
  await Promise.all([...document.images].map((i) => {
    i.loading = "eager";
    return i.complete ? null : new Promise((done) => { i.onload = i.onerror = done; });
  }));
  if (window.MathJax && MathJax.startup && MathJax.startup.promise) await MathJax.startup.promise;
  await document.fonts.ready;
  return true;
})()
"""


def _chromium() -> str:
    path = os.environ.get("CHROMIUM") or shutil.which("chromium")
    if path:
        return path
    reason = "Chromium is not installed (make browser: apt-get install chromium)"
    if os.environ.get("CI"):
        pytest.fail(f"{reason}; CI must test the site in a browser")
    pytest.skip(reason)


@contextlib.contextmanager
def chromium(binary: str, profile: Path):
    """A headless Chromium with a fresh profile; yields its DevTools websocket address."""
    process = subprocess.Popen(
        [binary, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "about:blank"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.exists() and len(port_file.read_text().split()) >= 2):
            if process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"Chromium did not start (exit code {process.poll()})")
            time.sleep(0.05)
        port, path = port_file.read_text().split()[:2]
        yield f"ws://127.0.0.1:{port}{path}"
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


class Browser:
    """One page of the browser behind ``socket``, over the DevTools Protocol."""

    def __init__(self, socket):
        self.socket = socket
        self.next_id = 0
        self.events: list[dict] = []
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        attached = self.call("Target.attachToTarget", targetId=target, flatten=True)
        self.session = attached["sessionId"]
        for domain in ("Page", "Runtime", "Log"):
            self.call(f"{domain}.enable", session=True)
        self.call(
            "Emulation.setDeviceMetricsOverride",
            session=True, width=WIDTH, height=HEIGHT, deviceScaleFactor=1, mobile=False,
        )  # fmt: skip

    def call(self, method: str, session: bool = False, timeout: float = 60, **params) -> dict:
        self.next_id += 1
        message = {"id": self.next_id, "method": method, "params": params}
        if session:
            message["sessionId"] = self.session
        self.socket.send(json.dumps(message))
        deadline = time.monotonic() + timeout
        while True:
            reply = json.loads(self.socket.recv(timeout=max(0.1, deadline - time.monotonic())))
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            if "method" in reply:
                self.events.append(reply)

    def wait_for(self, method: str, timeout: float = 60) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            for i, event in enumerate(self.events):
                if event["method"] == method:
                    return self.events.pop(i)
            reply = json.loads(self.socket.recv(timeout=max(0.1, deadline - time.monotonic())))
            if "method" in reply:
                self.events.append(reply)

    def evaluate(self, expression: str):
        result = self.call(
            "Runtime.evaluate", session=True, expression=expression, awaitPromise=True,
            returnByValue=True,
        )  # fmt: skip
        if "exceptionDetails" in result:
            raise RuntimeError(result["exceptionDetails"])
        return result["result"].get("value")

    def open(self, url: str) -> dict:
        """Load ``url``, let it settle, and return what :data:`MEASURE` reports, with the
        console's errors under ``errors``."""
        self.events.clear()
        self.call("Page.navigate", session=True, url=url)
        self.wait_for("Page.loadEventFired")
        self.evaluate(SETTLE)
        report = json.loads(self.evaluate(MEASURE))
        report["errors"] = [_error(e) for e in self.events if _error(e)]
        return report


def _error(event: dict) -> str | None:
    """A console error, an uncaught exception or an error of the browser's log, as one line."""
    method, params = event["method"], event.get("params", {})
    if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
        args = params.get("args", [])
        return "console: " + " ".join(str(a.get("value", a.get("description"))) for a in args)
    if method == "Runtime.exceptionThrown":
        details = params["exceptionDetails"]
        return "exception: " + details.get("exception", {}).get("description", details["text"])
    if method == "Log.entryAdded" and params["entry"]["level"] == "error":
        entry = params["entry"]
        return f"log: {entry['text']} {entry.get('url', '')}".strip()
    return None


@pytest.fixture(scope="module")
def browser_binary() -> str:
    return _chromium()  # before the site is built: a missing browser fails (or skips) at once


# Of the source listings (viewcode's _modules/, one page per module, all of one layout), these.
SOURCE_PAGES = ("_modules/index.html", "_modules/jaxattn/trainer/train.html")


def site_pages(site: Path) -> list[str]:
    """Every page of the site but the theme's fragments and most source listings."""
    names = sorted(p.relative_to(site).as_posix() for p in site.rglob("*.html"))
    return [n for n in names if not n.startswith(("_static/", "_modules/")) or n in SOURCE_PAGES]


@pytest.fixture(scope="module")
def pages(browser_binary, docs_site, tmp_path_factory) -> dict[str, dict]:
    """The pages of :func:`site_pages`, as the browser reports them."""
    from websockets.sync.client import connect

    profile = tmp_path_factory.mktemp("chromium-profile")
    with chromium(browser_binary, profile) as url, connect(url, max_size=None) as socket:
        browser = Browser(socket)
        return {name: browser.open((docs_site / name).as_uri()) for name in site_pages(docs_site)}


def test_every_page_is_opened(pages):
    for page in ("index", "getting-started", "cli", "library", "notebooks/explore_qtables"):
        assert f"{page}.html" in pages, page
    assert set(SOURCE_PAGES) <= set(pages)
    assert sum(p.startswith("results/") for p in pages) >= 5
    assert sum(p.startswith("api/") for p in pages) >= 6


def test_every_image_loads(pages):
    broken = {page: r["images"] for page, r in pages.items() if r["images"]}
    assert not broken, broken


def test_every_page_fits_1280_px(pages):
    wide = {
        page: r["wide"] or [f"document {r['scrollWidth']} px wide"]
        for page, r in pages.items()
        if r["wide"] or r["scrollWidth"] > WIDTH
    }
    assert not wide, wide


def test_no_code_block_or_table_is_cut(pages):
    cut = {page: r["cut"] for page, r in pages.items() if r["cut"]}
    assert not cut, cut


def test_no_raw_tex_is_left(pages):
    tex = {page: r["tex"] for page, r in pages.items() if r["tex"]}
    assert not tex, tex
    # the notebook's maths was typeset, by the MathJax the site serves
    notebook = pages["notebooks/explore_qtables.html"]
    assert notebook["typeset"] > 10 and notebook["untypeset"] == 0, notebook["untypeset"]
    assert "Q₃ and D₂" in pages["index.html"]["text"]  # a title's maths in a table of contents


def test_no_console_errors(pages):
    errors = {page: r["errors"] for page, r in pages.items() if r["errors"]}
    assert not errors, errors


def test_every_code_block_has_a_copy_button(pages):
    missing = {
        page: f"{r['copyButtons']} buttons for {r['blocks']} code blocks"
        for page, r in pages.items()
        if r["copyButtons"] != r["blocks"]
    }
    assert not missing, missing
    assert pages["getting-started.html"]["blocks"] >= 6
    assert pages["notebooks/explore_qtables.html"]["blocks"] >= 15  # its code cells too


def _fenced_blocks(markdown: str) -> list[str]:
    """The text of each fenced code block of a MyST page, as written."""
    blocks, block = [], None
    for line in markdown.splitlines():
        if line.startswith("```") and block is None and not line.startswith("```{"):
            block = []
        elif line.startswith("```") and block is not None:
            blocks.append("\n".join(block))
            block = None
        elif block is not None:
            block.append(line)
    return blocks


def test_a_copy_button_copies_its_block_as_written(browser_binary, docs_site, tmp_path):
    """Clicked (a real mouse click), each copy button of the getting-started page puts its
    block's text on the clipboard exactly as docs/getting-started.md has it, and says so."""
    from websockets.sync.client import connect

    source = Path(__file__).parents[1] / "docs" / "getting-started.md"
    written = _fenced_blocks(source.read_text())
    with chromium(browser_binary, tmp_path) as url, connect(url, max_size=None) as socket:
        browser = Browser(socket)
        browser.call("Browser.grantPermissions", permissions=["clipboardReadWrite"])
        assert browser.open((docs_site / "getting-started.html").as_uri())["blocks"] == len(written)
        for i, text in enumerate(written):
            where = json.loads(browser.evaluate(f"""(() => {{
              const button = document.querySelectorAll("button.copybtn")[{i}];
              button.scrollIntoView({{block: "center"}});
              const r = button.getBoundingClientRect();
              return JSON.stringify({{x: r.x + r.width / 2, y: r.y + r.height / 2}});
            }})()"""))  # fmt: skip
            for kind in ("mousePressed", "mouseReleased"):
                browser.call("Input.dispatchMouseEvent", session=True, type=kind, button="left",
                             clickCount=1, **where)  # fmt: skip
            assert browser.evaluate("navigator.clipboard.readText()") == text, i
            tooltip = f'document.querySelectorAll("button.copybtn")[{i}].dataset.tooltip'
            assert browser.evaluate(tooltip) == "Copied!", i


def test_the_cli_page_shows_options_as_typed(pages):
    text = pages["cli.html"]["text"]
    for typed in ("--set", "--sweep", "--sweep 'learner.alpha=0.08;0.04'", "examples:"):
        assert typed in text, typed
    for smart in ("\u2013", "\u2014", "\u2018", "\u2019", "\u201c", "\u201d"):  # dashes, quotes
        assert smart not in text, smart
