"""``hybridfluid render``: a run folder's frames as PNG stills or an MP4, with the viewer's look.

There is no second renderer: the frames are drawn by the live viewer's own ``FluidView``
(``viewer/static/render.js``: the sphere impostors, colour maps, background, tank outline
with its periodic faces dashed, the scene's obstacles, floor) in headless Chromium, driven
by Playwright. ``viewer/static/render.html`` and ``still.js`` are that page without the
server; its files are handed to the browser by a Playwright route from the static folder
(no port is opened). For every frame, Python reads the ``.npz``, computes the colour values,
hands them to the page (base64 float32), waits for the page to draw and composite, and takes
a screenshot of the viewport.

Colours: the viewer scales each frame's colour field over its own 1st..99th percentile; a
movie would flicker with that, so here one range serves every frame, the same percentiles
over up to :data:`RANGE_SAMPLE_FRAMES` frames spread over the whole run (or ``--color-range``).

Outputs are whole files only. Stills are ``OUT/frame_NNNNNN.png`` (the run's frame numbers),
each written atomically, with ``OUT/render.json`` recording the options they were drawn with:
a rerun with the same options skips the PNGs already there, one with other options removes
them and draws again. An MP4 (H.264, yuv420p, by imageio-ffmpeg's ffmpeg) is written under a
temporary name in its folder and renamed when complete.

Playwright, Chromium and imageio-ffmpeg are needed only by this command; they are imported
when it runs.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import math
import os
import re
import shutil
import sys
import time
import tomllib
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hybridfluid.io.atomic import atomic_path, is_tmp_name, write_atomic, write_json
from hybridfluid.io.frames import (
    FRAMES_DIR,
    Frame,
    frame_files,
    frame_name,
    read_frame,
    scene_spacing,
)
from hybridfluid.viewer.protocol import colour_scalar, obstacle_info

__all__ = [
    "COLOR_MODES",
    "Camera",
    "RenderError",
    "RenderOptions",
    "RunInfo",
    "StillRenderer",
    "add_arguments",
    "load_run",
    "main",
    "render",
]

PROG = "hybridfluid render"

#: Colour modes, as the viewer's (``protocol.COLOUR_MODES``); the viewer starts with speed.
COLOR_MODES = ("speed", "density", "pressure", "plain")
DEFAULT_COLOR = "speed"  # app.js: state.colourBy = 'speed'
DEFAULT_WIDTH, DEFAULT_HEIGHT = 1280, 720
MIN_SIZE, MAX_SIZE = 16, 8192  # px; Chromium's viewport and textures stay well within
DEFAULT_FPS = 30.0  # a movie's rate when the run recorded none (hybridfluid run --fps 0)
#: The colour range is taken over at most this many frames, spread evenly over the run.
RANGE_SAMPLE_FRAMES = 64
RANGE_PERCENTILES = (1.0, 99.0)  # as the viewer's encode_frame
#: The options record beside the stills; its ``version`` changes when the picture would.
OPTIONS_NAME = "render.json"
OPTIONS_VERSION = 1
#: H.264 quality (constant rate factor: 0 lossless .. 51 worst; 18 looks lossless to most).
MP4_CRF = 18

STATIC_DIR = Path(__file__).parent / "viewer" / "static"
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
_PNG_RE = re.compile(r"^frame_(\d{6,})\.png$")


class RenderError(ValueError):
    """A mistake in the command line or its inputs; the message names the option."""


# --- options -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Camera:
    """Where the picture is seen from; None keeps the viewer's default framing for that part
    (``FluidView.frame``: the whole box, seen from the front, above and to the right).

    Attributes:
        eye: camera position, m (world coordinates, y up).
        target: the point at the picture's centre, m.
        fov: vertical field of view, degrees (the viewer's is 40).
    """

    eye: tuple[float, float, float] | None = None
    target: tuple[float, float, float] | None = None
    fov: float | None = None


@dataclass(frozen=True)
class RenderOptions:
    """Everything that decides the pixels of a frame (recorded beside the stills).

    Attributes:
        width, height: picture size, px.
        color_by: colour mode, one of :data:`COLOR_MODES`.
        color_range: the values mapped to the colour map's ends (the field's unit: m/s,
            kg/m^3, Pa); None: from the run (see the module docstring).
        camera: the camera as requested.
    """

    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT
    color_by: str = DEFAULT_COLOR
    color_range: tuple[float, float] | None = None
    camera: Camera = Camera()


@dataclass(frozen=True)
class RunInfo:
    """What the renderer needs of a run folder.

    Attributes:
        run_dir: the folder.
        frames: the finished frames as (index, path), sorted by index.
        lo, hi: the domain's corners, m.
        spacing: initial particle spacing, m (the drawn spheres' diameter, as in the viewer).
        fps: the run's frame rate from manifest.json; None when it recorded none.
        identity: what changes when the run is made again (for the options record).
        obstacles: the scene's ``[[obstacle]]`` solids as the viewer's scene event carries
            them (:func:`hybridfluid.viewer.protocol.obstacle_info`).
        periodic: whether the box wraps around along x, y, z (``[domain] periodic``).
    """

    run_dir: Path
    frames: list[tuple[int, Path]]
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    spacing: float
    fps: float | None
    identity: dict[str, Any]
    obstacles: tuple[dict[str, Any], ...] = ()
    periodic: tuple[bool, bool, bool] = (False, False, False)

    @property
    def centre(self) -> np.ndarray:
        """The domain's centre, m."""
        return 0.5 * (np.array(self.lo) + np.array(self.hi))


def load_run(run_dir: str | os.PathLike[str]) -> RunInfo:
    """Read a run folder's domain, spacing, frame rate and frame list; RenderError when it
    is not a run folder or has no frames."""
    folder = Path(run_dir)
    if not folder.is_dir():
        raise RenderError(f"RUN_DIR {str(folder)!r}: no such folder")
    scene_path = folder / "scene.toml"
    if not scene_path.is_file() or not (folder / FRAMES_DIR).is_dir():
        raise RenderError(
            f"RUN_DIR {str(folder)!r} is not a run folder: it needs scene.toml and "
            f"{FRAMES_DIR}/ (hybridfluid run SCENE --out DIR writes them)"
        )
    try:
        scene_text = scene_path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise RenderError(
            f"RUN_DIR {str(folder)!r}: scene.toml is not a UTF-8 text file ({exc.reason} at "
            f"byte {exc.start})"
        ) from None
    try:
        scene = tomllib.loads(scene_text)
        lo = tuple(float(c) for c in scene["domain"]["lo"])
        hi = tuple(float(c) for c in scene["domain"]["hi"])
    except RecursionError:
        raise RenderError(
            f"RUN_DIR {str(folder)!r}: scene.toml is not valid TOML (nested too deeply)"
        ) from None
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError, OverflowError) as exc:
        raise RenderError(
            f"RUN_DIR {str(folder)!r}: scene.toml has no readable [domain] lo/hi ({exc})"
        ) from exc
    if len(lo) != 3 or len(hi) != 3 or not all(b > a for a, b in zip(lo, hi, strict=True)):
        raise RenderError(f"RUN_DIR {str(folder)!r}: scene.toml's domain {lo}..{hi} is not a box")
    try:
        spacing = scene_spacing(scene, "scene.toml")  # the spheres' size
    except ValueError as exc:
        raise RenderError(f"RUN_DIR {str(folder)!r}: {exc}") from None
    obstacles, periodic = _solids(scene, folder)
    manifest: dict[str, Any] = {}
    manifest_path = folder / "manifest.json"
    if manifest_path.is_file():
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise RenderError(
                f"RUN_DIR {str(folder)!r}: manifest.json is not JSON ({exc})"
            ) from exc
    fps = manifest.get("fps")
    fps = float(fps) if isinstance(fps, (int, float)) and fps > 0 else None
    frames = frame_files(folder)
    if not frames:
        raise RenderError(
            f"RUN_DIR {str(folder)!r} has no frames yet ({FRAMES_DIR}/frame_NNNNNN.npz)"
        )
    identity = {
        "run_dir": str(folder.resolve()),
        "started_at": manifest.get("started_at"),
        "scene_sha256": hashlib.sha256(scene_text.encode("utf-8")).hexdigest(),
    }
    return RunInfo(folder, frames, lo, hi, float(spacing), fps, identity, obstacles, periodic)


def _solids(
    scene: dict[str, Any], folder: Path
) -> tuple[tuple[dict[str, Any], ...], tuple[bool, bool, bool]]:
    """A run's scene.toml's obstacles (drawn as the viewer draws them) and periodic axes."""
    raw = scene.get("obstacle", [])
    axes = scene["domain"].get("periodic", [])
    try:
        if not isinstance(raw, list):
            raise ValueError("obstacle: expected [[obstacle]] tables")
        obstacles = tuple(obstacle_info(raw))
        if not isinstance(axes, list) or not set(axes) <= {"x", "y", "z"}:
            raise ValueError(f"domain.periodic = {axes!r}: expected axes from 'x', 'y', 'z'")
    except ValueError as exc:
        raise RenderError(f"RUN_DIR {str(folder)!r}: scene.toml: {exc}") from None
    periodic = tuple(a in axes for a in ("x", "y", "z"))
    return obstacles, periodic  # type: ignore[return-value]


def parse_frames(text: str | None, count: int) -> range:
    """``--frames``: ``START:STOP:STEP`` (STOP exclusive, each part optional) or one frame
    number, over the positions 0..count-1 of the run's frames."""
    if text is None:
        return range(count)
    allowed = (
        f"expected FRAME (0 to {count - 1}) or START:STOP[:STEP] with 0 <= START < STOP <= "
        f"{count} (STOP exclusive: the run has {count} frame(s)), e.g. 0:{count}:2"
    )
    parts = text.split(":")
    if len(parts) > 3 or (len(parts) == 1 and not parts[0].strip()):
        raise RenderError(f"--frames {text!r}: {allowed}")
    try:
        values = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise RenderError(f"--frames {text!r}: {allowed}") from None
    if len(values) == 1:
        start, stop, step = values[0], values[0] + 1, 1  # type: ignore[operator]
    else:
        start, stop = values[0], values[1]
        step = values[2] if len(values) == 3 else None
        start = 0 if start is None else start
        stop = count if stop is None else stop
        step = 1 if step is None else step
    if step < 1:
        raise RenderError(f"--frames {text!r}: the step must be 1 or more")
    if not 0 <= start < count or not start < stop <= count:
        raise RenderError(f"--frames {text!r}: out of bounds; {allowed}")
    return range(start, stop, step)


def parse_vector(text: str, option: str) -> tuple[float, float, float]:
    """``X,Y,Z`` -> three finite floats."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise RenderError(
            f"{option} {text!r}: expected X,Y,Z (three numbers in metres, world coordinates "
            "with y up), e.g. 2.0,1.5,3.0"
        )
    return values  # type: ignore[return-value]


def check_camera(camera: Camera, run: RunInfo) -> None:
    """Refuse a camera that cannot give a picture: eye on the target, a vertical view (the
    picture's up is +y, as in the viewer), a field of view out of range."""
    if camera.fov is not None and not 1.0 <= camera.fov <= 170.0:
        raise RenderError(
            f"--fov {camera.fov:g}: expected a vertical field of view from 1 to 170 degrees "
            "(the viewer's is 40)"
        )
    if camera.eye is None:
        return
    target = np.array(camera.target) if camera.target is not None else run.centre
    view = target - np.array(camera.eye)
    length = float(np.linalg.norm(view))
    where = "--camera-target" if camera.target is not None else "the box's centre"
    if length < 1e-9:
        raise RenderError(
            f"--camera-eye {_fmt(camera.eye)}: the eye is on the target ({where}); move it away"
        )
    if math.hypot(view[0], view[2]) < 1e-3 * length:
        raise RenderError(
            f"--camera-eye {_fmt(camera.eye)}: looking straight down or up at {where}; the "
            "picture's up is +y, so the view needs some horizontal offset (e.g. move the eye "
            "a little along z)"
        )


def _fmt(v: Sequence[float]) -> str:
    return ",".join(f"{c:g}" for c in v)


def colour_range(run: RunInfo, mode: str) -> tuple[float, float]:
    """The 1st..99th percentile of the colour field over up to RANGE_SAMPLE_FRAMES frames
    spread evenly over the whole run (not only the frames rendered: the stills of one run
    then share one scale whichever frames are drawn)."""
    if mode == "plain":
        return (0.0, 1.0)
    n = len(run.frames)
    picks = np.unique(np.linspace(0, n - 1, min(n, RANGE_SAMPLE_FRAMES)).round().astype(int))
    values = []
    for k in picks:
        frame = read_frame(run.frames[k][1])
        values.append(colour_scalar(mode, frame.v, frame.rho, frame.p))
    lo, hi = (float(c) for c in np.percentile(np.concatenate(values), RANGE_PERCENTILES))
    if not hi > lo:
        hi = lo + 1.0  # a uniform field (a fluid at rest): one colour, not a division by 0
    return (lo, hi)


def normalised_colour(frame: Frame, mode: str, value_range: tuple[float, float]) -> np.ndarray:
    """The frame's colour field mapped to [0, 1] over ``value_range`` (float32)."""
    if mode == "plain":
        return np.zeros(frame.n, dtype=np.float32)
    lo, hi = value_range
    c = colour_scalar(mode, frame.v, frame.rho, frame.p)
    return np.clip((c - np.float32(lo)) / np.float32(hi - lo), 0.0, 1.0).astype(np.float32)


# --- the page ----------------------------------------------------------------------------------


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

    def setup(self, run: RunInfo, *, color_by: str, camera: Camera) -> dict[str, Any]:
        """Box (its periodic faces dashed), obstacles, sphere size, colour mode and camera;
        returns the camera used
        ``{eye, target, fov}`` (the viewer's default framing filled in) and the canvas size."""
        used = self.page.evaluate(
            "(a) => hfStill.setup(a)",
            {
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


# --- outputs -------------------------------------------------------------------------------------


def _record(options: RenderOptions, run: RunInfo, value_range: tuple[float, float]) -> dict:
    """The options record of a stills folder: whatever decides the pixels."""
    return {
        "version": OPTIONS_VERSION,
        "width": options.width,
        "height": options.height,
        "color_by": options.color_by,
        "color_range": list(value_range),
        "camera": asdict(options.camera),
        "run": run.identity,
    }


def _existing_pngs(folder: Path) -> dict[int, Path]:
    found = {}
    for entry in os.scandir(folder):
        match = _PNG_RE.match(entry.name)
        if match and entry.is_file():
            found[int(match.group(1))] = Path(entry.path)
    return found


def _prepare_stills(out: Path, record: dict, *, overwrite: bool, note: Any) -> dict[int, Path]:
    """Make ``out`` ready for stills with ``record``'s options; the PNGs that can be kept."""
    out.mkdir(parents=True, exist_ok=True)
    for entry in os.scandir(out):  # leftovers of an interrupted render
        if is_tmp_name(entry.name) and entry.is_file():
            Path(entry.path).unlink(missing_ok=True)
    existing = _existing_pngs(out)
    record_path = out / OPTIONS_NAME
    old = None
    if record_path.is_file():
        try:
            old = json.loads(record_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            old = None
    if existing and old is None and not overwrite:
        raise RenderError(
            f"--out {str(out)!r} holds {len(existing)} frame PNG(s) without a readable "
            f"{OPTIONS_NAME} (not stills of this command): choose another folder or pass "
            "--overwrite to replace them"
        )
    # same options (a JSON round trip: tuples become lists): keep what is there
    if old == json.loads(json.dumps(record)) and not overwrite:
        return existing
    if existing:
        why = "--overwrite" if overwrite else "the options changed since they were rendered"
        note(f"removing the {len(existing)} PNG(s) in {out} ({why})")
    # the old PNGs go before the new record is written: an interruption in between leaves
    # the old record with fewer of its PNGs, never PNGs under a record they do not match
    for path in existing.values():
        path.unlink(missing_ok=True)
    write_json(record_path, record)
    return {}


def _progress(total: int, *, quiet: bool, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc=desc, file=sys.stderr, disable=quiet, leave=True)


def render(
    run_dir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    options: RenderOptions = RenderOptions(),
    frames: str | None = None,
    fps: float | None = None,
    overwrite: bool = False,
    quiet: bool = False,
) -> dict[str, Any]:
    """Render the run in ``run_dir`` to ``out``: a ``.mp4`` file or a folder of PNG stills.

    Returns a summary: ``rendered``, ``skipped`` (stills already there), ``seconds`` (drawing
    and writing), ``frames_per_second``, ``camera`` (as used), ``color_range``, ``out``.
    RenderError on bad options or inputs, before anything is written.
    """
    run = load_run(run_dir)
    out = Path(out)
    movie = out.suffix.lower() == ".mp4"
    if not movie and out.suffix and not out.is_dir():
        raise RenderError(f"--out {str(out)!r}: expected a .mp4 file, or a folder for PNG stills")
    if options.color_by not in COLOR_MODES:
        raise RenderError(
            f"--color-by {options.color_by!r}: expected one of {', '.join(COLOR_MODES)}"
        )
    for name, size in (("--width", options.width), ("--height", options.height)):
        if not MIN_SIZE <= size <= MAX_SIZE:
            raise RenderError(f"{name} {size}: expected {MIN_SIZE} to {MAX_SIZE} pixels")
        if movie and size % 2:
            raise RenderError(
                f"{name} {size}: an MP4 (H.264, yuv420p) needs even sizes; use {size + 1} or "
                f"{size - 1}"
            )
    if options.color_range is not None:
        lo, hi = options.color_range
        if not hi > lo:
            raise RenderError(f"--color-range {_fmt(options.color_range)}: expected LO,HI, LO < HI")
    check_camera(options.camera, run)
    selected = [run.frames[k] for k in parse_frames(frames, len(run.frames))]
    if movie:
        if fps is None:
            fps = run.fps if run.fps is not None else DEFAULT_FPS
        if not (math.isfinite(fps) and 0 < fps <= 1000):
            raise RenderError(f"--fps {fps:g}: expected a frame rate above 0, at most 1000")
        if out.exists() and not overwrite:
            raise RenderError(f"--out {str(out)!r} exists: pass --overwrite to replace it")
        if out.is_dir():
            raise RenderError(f"--out {str(out)!r} is a folder, not an .mp4 file")
    elif fps is not None:
        raise RenderError("--fps: only for an .mp4 --out (stills have no frame rate)")

    note = (lambda _msg: None) if quiet else (lambda msg: print(f"{PROG}: {msg}", file=sys.stderr))
    value_range = options.color_range or colour_range(run, options.color_by)
    if movie:
        todo, skipped = selected, 0
    else:
        kept = _prepare_stills(
            out, _record(options, run, value_range), overwrite=overwrite, note=note
        )
        todo = [(i, p) for i, p in selected if i not in kept]
        skipped = len(selected) - len(todo)
        if skipped:
            note(f"{skipped} of {len(selected)} PNG(s) already rendered with these options")
    summary: dict[str, Any] = {
        "out": str(out),
        "rendered": 0,
        "skipped": skipped,
        "seconds": 0.0,
        "frames_per_second": None,
        "camera": None,
        "color_range": value_range,
    }
    if not todo:
        return summary

    start = time.perf_counter()
    with StillRenderer(width=options.width, height=options.height) as page:
        used = page.setup(run, color_by=options.color_by, camera=options.camera)
        summary["camera"] = {k: used[k] for k in ("eye", "target", "fov")}
        note(
            f"camera: --camera-eye {_fmt(used['eye'])} --camera-target {_fmt(used['target'])} "
            f"--fov {used['fov']:g}"
        )
        if used["width"] != options.width or used["height"] != options.height:
            raise RuntimeError(
                f"the page's canvas is {used['width']}x{used['height']}, not "
                f"{options.width}x{options.height}"
            )
        start = time.perf_counter()  # the browser's start is not part of the drawing rate
        frames_iter = _drawn(page, todo, options, value_range)
        with _progress(len(todo), quiet=quiet, desc="render") as bar:
            if movie:
                _write_mp4(out, frames_iter, options, fps, bar)  # type: ignore[arg-type]
            else:
                for index, png in frames_iter:
                    write_atomic(out / f"{frame_name(index)}.png", png)
                    bar.update(1)
    seconds = time.perf_counter() - start
    summary.update(
        rendered=len(todo),
        seconds=seconds,
        frames_per_second=len(todo) / seconds if seconds > 0 else None,
    )
    return summary


def _drawn(
    page: StillRenderer,
    todo: list[tuple[int, Path]],
    options: RenderOptions,
    value_range: tuple[float, float],
) -> Iterator[tuple[int, bytes]]:
    """(frame index, PNG) for each frame to draw, in order."""
    for index, path in todo:
        frame = read_frame(path)
        yield index, page.draw(frame.x, normalised_colour(frame, options.color_by, value_range))


def _write_mp4(
    out: Path, frames: Iterator[tuple[int, bytes]], options: RenderOptions, fps: float, bar: Any
) -> None:
    """Encode the PNGs into an H.264 MP4 at ``out`` (a temporary name, renamed when done)."""
    try:
        import imageio.v3 as iio
        import imageio_ffmpeg
    except ImportError:
        raise RenderError(
            "an .mp4 --out needs imageio and imageio-ffmpeg: pip install imageio imageio-ffmpeg"
        ) from None
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        writer = imageio_ffmpeg.write_frames(
            str(tmp),
            (options.width, options.height),
            fps=fps,
            codec="libx264",
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            quality=None,  # the rate factor below instead
            macro_block_size=2,  # even sizes only (checked): never a rescale
            output_params=["-crf", str(MP4_CRF), "-movflags", "+faststart", "-f", "mp4"],
        )
        writer.send(None)
        try:
            for _index, png in frames:
                rgb = iio.imread(png, extension=".png")[..., :3]
                writer.send(np.ascontiguousarray(rgb, dtype=np.uint8))
                bar.update(1)
        finally:
            writer.close()  # ffmpeg finishes the file (or is stopped on an error)


# --- the command line ----------------------------------------------------------------------------

_EPILOG = f"""\
output:
  --out movie.mp4   one H.264 (yuv420p) file, written under a temporary name and renamed
                    when complete; an existing file needs --overwrite
  --out DIR         PNG stills DIR/frame_NNNNNN.png (the run's frame numbers), each written
                    whole, and DIR/{OPTIONS_NAME} with the options: a rerun with the same
                    options skips the PNGs already there, other options draw them all again

camera:
  The default is the live viewer's opening view of the run's box; the camera used is printed,
  ready to edit: --camera-eye X,Y,Z --camera-target X,Y,Z --fov DEG (metres, y up; any one
  alone keeps the others' defaults).

colours:
  One range for every frame (the viewer's 1st..99th percentile, over the whole run), so a
  movie does not flicker; --color-range LO,HI sets it (m/s, kg/m^3 or Pa).

examples:
  hybridfluid render runs/dam --out dam.mp4
  hybridfluid render runs/dam --out stills --frames 0:100:10 --width 1920 --height 1080
  hybridfluid render runs/dam --out top.mp4 --camera-eye 0.8,3,0.9 --camera-target 0.8,0,0.2
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``render`` subcommand's arguments (its description and epilog included)."""
    parser.description = (
        "Render a run folder's frames as an MP4 or PNG stills, with the live viewer's look "
        "(its own renderer, in headless Chromium)."
    )
    parser.epilog = _EPILOG
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a run folder (hybridfluid run --out)")
    parser.add_argument(
        "--out", required=True, metavar="PATH", help="a .mp4 file, or a folder for PNG stills"
    )
    parser.add_argument(
        "--frames",
        metavar="RANGE",
        help="START:STOP[:STEP] over the run's frames, STOP exclusive, or one FRAME (default all)",
    )
    parser.add_argument(
        "--width", type=int, default=DEFAULT_WIDTH, help=f"px (default {DEFAULT_WIDTH})"
    )
    parser.add_argument(
        "--height", type=int, default=DEFAULT_HEIGHT, help=f"px (default {DEFAULT_HEIGHT})"
    )
    parser.add_argument(
        "--fps", type=float, help="the movie's frame rate (default the run's, from manifest.json)"
    )
    parser.add_argument(
        "--color-by",
        default=DEFAULT_COLOR,
        metavar="MODE",
        help=f"{' | '.join(COLOR_MODES)} (default {DEFAULT_COLOR}, as the viewer)",
    )
    parser.add_argument("--color-range", metavar="LO,HI", help="values at the colour map's ends")
    parser.add_argument("--camera-eye", metavar="X,Y,Z", help="camera position, m")
    parser.add_argument("--camera-target", metavar="X,Y,Z", help="the point looked at, m")
    parser.add_argument("--fov", type=float, help="vertical field of view, degrees (default 40)")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an existing .mp4, or redraw all stills"
    )
    parser.add_argument("--quiet", "-q", action="store_true", help="no progress bar or notes")


def _options(args: argparse.Namespace) -> RenderOptions:
    color_range = None
    if args.color_range is not None:
        parts = args.color_range.split(",")
        try:
            color_range = tuple(float(p) for p in parts)
        except ValueError:
            color_range = ()
        if len(color_range) != 2 or not all(math.isfinite(v) for v in color_range):
            raise RenderError(
                f"--color-range {args.color_range!r}: expected LO,HI (two numbers, LO < HI)"
            )
    eye = None if args.camera_eye is None else parse_vector(args.camera_eye, "--camera-eye")
    target = (
        None if args.camera_target is None else parse_vector(args.camera_target, "--camera-target")
    )
    return RenderOptions(
        width=args.width,
        height=args.height,
        color_by=args.color_by,
        color_range=color_range,  # type: ignore[arg-type]
        camera=Camera(eye=eye, target=target, fov=args.fov),
    )


def main(args: argparse.Namespace) -> int:
    """Run ``hybridfluid render`` with parsed ``args``; the exit code (2: a user mistake)."""
    try:
        summary = render(
            args.run_dir,
            args.out,
            options=_options(args),
            frames=args.frames,
            fps=args.fps,
            overwrite=args.overwrite,
            quiet=args.quiet,
        )
    except RenderError as exc:
        print(f"hybridfluid: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"{PROG}: interrupted (the PNGs written are whole and a rerun goes on from them; "
            "an unfinished .mp4 is not kept)",
            file=sys.stderr,
        )
        return 130
    if not args.quiet:
        rate = summary["frames_per_second"]
        done = f"{summary['rendered']} frame(s) rendered"
        if rate:
            done += f" in {summary['seconds']:.1f} s ({rate:.2f} frames/s)"
        if summary["skipped"]:
            done += f", {summary['skipped']} already there"
        print(f"{PROG}: {done} -> {summary['out']}", file=sys.stderr)
    return 0


if __name__ == "__main__":  # python -m hybridfluid.render RUN_DIR --out ...
    _parser = argparse.ArgumentParser(prog=PROG)
    add_arguments(_parser)
    sys.exit(main(_parser.parse_args()))
