"""The live viewer inline in a notebook (``hybridfluid.viewer.show(sim)``, viewer/notebook.py):
a real Jupyter kernel (ipykernel, driven by nbclient) runs the cells, and headless Chromium opens
the cell's output, the ``<iframe>``, inside a page of another site (http://localhost, as a
notebook server's page is), while the viewer listens on 127.0.0.1.

Checked: the frame logs in and draws (the token in its path: a SameSite=Strict cookie would
not be sent to it there), the view follows the steps the notebook takes, a slider's change
from the page reaches the notebook's simulation, the page's run controls are refused with a
reason, and the page may not be framed by a foreign site. Without Chromium, Playwright or
the notebook packages the tests are skipped, unless CI is set: then they fail.
"""

from __future__ import annotations

import json
import os
import re
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import aiohttp
import pytest

from hybridfluid.viewer import protocol
from test_viewer_browser import WAIT_MS, in_thread


def _unavailable(why: str) -> None:
    message = f"{why}; the notebook viewer's tests need it"
    if os.environ.get("CI"):
        pytest.fail(message)
    pytest.skip(message)


class _Host:
    """A stand-in for the notebook server's page: http://localhost:PORT/ serves ``html``
    (the cell's output), so that the viewer's frame is on another site (127.0.0.1)."""

    def __init__(self) -> None:
        self.html = "<!doctype html><title>notebook</title>"
        host = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 - the http.server API
                body = host.html.encode()
                self.send_response(200)
                self.send_header("Content-Type", "text/html; charset=utf-8")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def url(self, name: str = "localhost") -> str:
        return f"http://{name}:{self.port}/"

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture(scope="module")
def kernel(warm_kernels: None) -> Iterator:
    """A real Jupyter kernel (this Python's ipykernel) with nbclient's cell runner."""
    try:
        import nbformat
        from nbclient import NotebookClient
    except ImportError:
        _unavailable("nbclient/nbformat are not installed")
    nb = nbformat.v4.new_notebook()
    client = NotebookClient(nb, timeout=600, kernel_name="python3", allow_errors=True)
    with client.setup_kernel():

        def run(source: str) -> list[dict]:
            cell = nbformat.v4.new_code_cell(source)
            nb.cells.append(cell)
            client.execute_cell(cell, len(nb.cells) - 1)
            errors = [o for o in cell.outputs if o.get("output_type") == "error"]
            assert not errors, "\n".join(o["ename"] + ": " + o["evalue"] for o in errors)
            return cell.outputs

        yield run


@pytest.fixture(scope="module")
def host() -> Iterator[_Host]:
    h = _Host()
    try:
        yield h
    finally:
        h.close()


def _text(outputs: list[dict]) -> str:
    return "".join(
        o.get("text", "")
        for o in outputs
        if o.get("output_type") == "stream" and o.get("name") == "stdout"
    )


def _iframe(outputs: list[dict]) -> str:
    for o in outputs:
        if o.get("output_type") == "display_data" and "text/html" in o.get("data", {}):
            return o["data"]["text/html"]
    raise AssertionError(f"no HTML display in the cell's outputs: {outputs}")


def _ws_scenario(url: str) -> dict:
    """Over the page's WebSocket (as the page logs in: the token in the query, the page's
    origin): a live parameter change, and a Start and a Reset, which are the notebook's."""
    base, token = re.fullmatch(r"(http://127\.0\.0\.1:\d+)/([\w-]+)/\?token=.*", url).groups()

    async def scenario() -> dict:
        async with aiohttp.ClientSession() as s:
            ws = await s.ws_connect(f"{base}/ws?token={token}", origin=base)
            await ws.send_str(json.dumps({"type": "hello", "version": protocol.PROTOCOL_VERSION}))
            replies: dict = {}
            await ws.send_str(
                json.dumps({"type": "set_params", "id": "p", "params": {"xsph_c": 0.125}})
            )
            await ws.send_str(json.dumps({"type": "control", "id": "c", "action": "start"}))
            await ws.send_str(json.dumps({"type": "control", "id": "r", "action": "reset"}))
            while len(replies) < 3:
                msg = await ws.receive(timeout=WAIT_MS / 1000)
                if msg.type == aiohttp.WSMsgType.TEXT:
                    event = json.loads(msg.data)
                    if event["type"] in ("ack", "error") and event.get("ref") in "pcr":
                        replies[event["ref"]] = event
            await ws.close()
            return replies

    return in_thread(scenario)


def test_the_notebook_drives_and_the_inline_view_follows(kernel, browser, host) -> None:
    out = kernel(
        "import hybridfluid as hf\nimport hybridfluid.viewer\n"
        "sim = hf.Simulation(hf.load_scene('dam_break', particles=2000, solver='pbf'))\n"
        "view = hf.viewer.show(sim, height=480)\n"
        "print(view.url)\n"
    )
    html = _iframe(out)
    url = _text(out).strip()
    assert re.fullmatch(r"http://127\.0\.0\.1:\d+/([\w-]+)/\?token=\1", url), url
    assert f'src="{url}"' in html.replace("&amp;", "&")
    # the cell's output in a page of another site, as the notebook server's page is
    host.html = f"<!doctype html><title>notebook</title><h1>cell output</h1>{html}"
    context = browser.new_context(viewport={"width": 1000, "height": 700})
    page = context.new_page()
    errors: list[str] = []
    page.on("console", lambda m: m.type == "error" and errors.append(m.text))
    try:
        page.goto(host.url("localhost"))
        page.wait_for_function(
            "() => [...document.querySelectorAll('iframe')].length == 1", timeout=WAIT_MS
        )
        page.wait_for_timeout(200)
        inner = next(f for f in page.frames if f.url.startswith(url.split("?")[0]))
        inner.wait_for_function(
            "window.hf && hf.state().connected && hf.state().frames > 0", timeout=WAIT_MS
        )
        assert inner.evaluate("hf.state().time") == 0
        # what the notebook drives is not offered: the run buttons, the scene, the fit
        assert inner.evaluate("hf.state().driver") == "notebook"
        assert inner.locator("#panel button[data-action=toggle]").is_hidden()
        assert inner.locator("#fit-button").is_hidden()
        assert inner.locator("#panel [data-control=look]").is_visible()
        # the notebook steps; the view follows while the cell runs, with no click in the page
        kernel("sim.advance_to(0.1)")
        inner.wait_for_function("hf.state().time >= 0.0999", timeout=WAIT_MS)
        # a live parameter from the page reaches the notebook's simulation; the run
        # controls are the notebook's: refused, saying so
        replies = _ws_scenario(url)
        assert replies["p"]["type"] == "ack", replies
        for ref in "cr":
            assert replies[ref]["type"] == "error", replies
            assert "the notebook drives this simulation" in replies[ref]["message"]
        assert _text(kernel("print(sim.params.xsph_c)")).strip() == "0.125"
        # a reset in the notebook shows in the page
        kernel("sim.reset()")
        inner.wait_for_function("hf.state().time === 0", timeout=WAIT_MS)
        Path(os.environ.get("HF_SCREENSHOTS", "/tmp")).joinpath("notebook-view.png").write_bytes(
            page.screenshot()
        )
        assert not errors, errors
    finally:
        context.close()
        kernel("view.close()")


def test_the_page_may_not_be_framed_by_a_foreign_site(kernel, browser, host) -> None:
    out = kernel("view2 = hf.viewer.show(sim, display=False); print(view2.url)")
    url = _text(out).strip()
    # the same <iframe>, in a page of a site that is not this machine's loopback by name
    # (Chromium maps the name to 127.0.0.1): the frame must stay empty
    host.html = f'<!doctype html><iframe src="{url}"></iframe>'
    name = "foreign.test"
    context = browser.new_context()
    page = context.new_page()
    try:
        context.route(
            re.compile(rf"http://{re.escape(name)}:{host.port}/.*"),
            lambda route: route.fulfill(status=200, content_type="text/html", body=host.html),
        )
        page.goto(f"http://{name}:{host.port}/")
        page.wait_for_timeout(3000)
        frames = [f for f in page.frames if f is not page.main_frame]
        assert frames, "no frame at all"
        # a refused frame holds the browser's error page, not the viewer
        for f in frames:
            assert f.evaluate("typeof window.hf") == "undefined", f.url
    finally:
        context.close()
        kernel("view2.close()")


def test_the_token_is_needed_in_the_path(kernel) -> None:
    out = kernel("view3 = hf.viewer.show(sim, display=False); print(view3.url)")
    url = _text(out).strip()
    base, token = re.fullmatch(r"(http://127\.0\.0\.1:\d+)/([\w-]+)/\?token=.*", url).groups()
    import urllib.error
    import urllib.request

    def status(path: str) -> int:
        try:
            with urllib.request.urlopen(base + path, timeout=10) as r:
                return r.status
        except urllib.error.HTTPError as e:
            return e.code

    try:
        assert status(f"/{token}/static/app.js") == 200
        assert status("/wrong-token/static/app.js") == 403
        assert status("/static/app.js") == 403  # no cookie, no token
        assert status(f"/{token}/") == 200
    finally:
        kernel("view3.close()")
