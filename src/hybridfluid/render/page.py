"""The viewer's own renderer in headless Chromium (:class:`StillRenderer`): the page, its
files served from the viewer's static folder by a Playwright route, no port opened."""

from __future__ import annotations

import base64
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from .options import Camera, RenderError
from .run_folder import RunInfo

STATIC_DIR = Path(__file__).parent.parent / "viewer" / "static"
# The page's origin: never resolved, every request to it is answered by the route below.
PAGE_ORIGIN = "http://hybridfluid-render.invalid"
_CONTENT_TYPES = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}
# Software WebGL: the same pixels on every machine (the viewer's browser tests and benchmark
# launch Chromium with these too).
CHROMIUM_ARGS = (
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
)
PAGE_TIMEOUT_MS = 60_000  # per page operation; a software draw of 1M particles takes seconds


def _chromium() -> str | None:
    """Chromium's executable on this machine (Debian's first), or None: Playwright's own."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


class StillRenderer:
    """The viewer's FluidView in headless Chromium: :meth:`setup` once, then :meth:`draw`
    per frame, which returns the PNG screenshot of the viewport. Use as a context manager.

    Args:
        width, height: picture size, px (the page's viewport, device scale factor 1).
    """

    def __init__(self, *, width: int, height: int) -> None:
        self.width = width
        self.height = height
        self._errors: list[str] = []
        self.page: Any = None

    def __enter__(self) -> StillRenderer:
        try:
            from playwright.sync_api import Error as PlaywrightError
            from playwright.sync_api import sync_playwright
        except ImportError:
            raise RenderError(
                "hybridfluid render needs Playwright: pip install playwright (it drives "
                "Chromium: Debian's package chromium, or `playwright install chromium`)"
            ) from None
        self._pw_context = sync_playwright()
        playwright = self._pw_context.__enter__()
        try:
            executable = _chromium()
            try:
                self._browser = playwright.chromium.launch(
                    executable_path=executable, headless=True, args=list(CHROMIUM_ARGS)
                )
            except PlaywrightError as exc:
                raise RenderError(
                    f"cannot start Chromium ({executable or 'Playwright`s own'}): "
                    f"{str(exc).splitlines()[0]}; install Debian's package chromium or run "
                    "`playwright install chromium`"
                ) from exc
            context = self._browser.new_context(
                viewport={"width": self.width, "height": self.height}, device_scale_factor=1
            )
            context.route(f"{PAGE_ORIGIN}/**", _serve_static)
            page = context.new_page()
            page.set_default_timeout(PAGE_TIMEOUT_MS)
            page.on("pageerror", lambda exc: self._errors.append(str(exc)))
            page.on(
                "console",
                lambda m: self._errors.append(m.text) if m.type == "error" else None,
            )
            page.goto(f"{PAGE_ORIGIN}/render.html")
            page.wait_for_function("window.hfStillReady === true || window.hfStillFailed != null")
            failed = page.evaluate("window.hfStillFailed ?? null")
            if failed is not None:
                raise RuntimeError(f"the render page cannot draw: {failed}")
            self.page = page
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._pw_context.__exit__(None, None, None)  # closes the browser with it

    def _check(self) -> None:
        if self._errors:
            raise RuntimeError(f"the render page failed: {'; '.join(self._errors)}")

    def setup(
        self, run: RunInfo, *, color_by: str, camera: Camera, look: str | None = None
    ) -> dict[str, Any]:
        """Box (its periodic faces dashed), obstacles, sphere size, colour mode, camera and
        look (``surface`` or ``particles``; None: the page's default); returns the camera
        used ``{eye, target, fov}`` (the viewer's default framing filled in), the canvas
        size, and ``look`` and ``lookReason`` as the page chose them."""
        used = self.page.evaluate(
            "(a) => hfStill.setup(a)",
            {
                "look": look,
                "lo": list(run.lo),
                "hi": list(run.hi),
                "spacing": run.spacing,
                "colourMode": color_by,
                "camera": asdict(camera),
                "obstacles": list(run.obstacles),
                "periodic": list(run.periodic),
            },
        )
        self._check()
        return used

    def draw(self, x: np.ndarray, colour: np.ndarray) -> bytes:
        """Draw particles at ``x`` (N, 3) with colour values in [0, 1] (N,); the PNG bytes."""
        pos = base64.b64encode(np.ascontiguousarray(x, dtype="<f4").tobytes()).decode("ascii")
        col = base64.b64encode(np.ascontiguousarray(colour, dtype="<f4").tobytes()).decode()
        self.page.evaluate("([p, c]) => hfStill.draw(p, c)", [pos, col])
        png = self.page.screenshot(type="png")
        self._check()
        return png


def _serve_static(route: Any) -> None:
    """Answer the page's requests from the static folder only (anything else: 404)."""
    path = route.request.url[len(PAGE_ORIGIN) :].split("?", 1)[0].lstrip("/")
    parts = path.split("/")
    target = STATIC_DIR.joinpath(*parts) if path else None
    if (
        target is None
        or any(p in ("", ".", "..") for p in parts)
        or target.suffix not in _CONTENT_TYPES
        or not target.is_file()
    ):
        route.fulfill(status=404, body="not found")
        return
    route.fulfill(status=200, content_type=_CONTENT_TYPES[target.suffix], body=target.read_bytes())
