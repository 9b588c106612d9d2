"""``hybridfluid render`` end to end: a real run folder, the viewer's renderer in real headless
Chromium (Debian's, driven by Playwright), real PNGs and a real H.264 MP4 read back with
imageio.

The pictures are checked against the camera model the command documents (eye, target,
vertical fov, y up, three.js' perspective projection), computed here independently: the
fluid's colours appear where the particles project and nowhere else, and the default camera
frames the whole box as the viewer does.

Without Chromium, Playwright or imageio the tests are skipped, unless the environment
variable CI is set: then they fail and say so.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hybridfluid import cli, render
from hybridfluid.io.frames import read_frame

try:
    import imageio.v2 as iio2
    import imageio.v3 as iio
except ImportError:  # pragma: no cover - handled by the requirements fixture
    iio = iio2 = None  # type: ignore[assignment]

SIZE = (400, 240)  # width, height: small (fast), even (MP4), not the default aspect
BACKGROUND = np.array([0x0D, 0x11, 0x17])  # render.js: renderer.setClearColor(0x0d1117)
STILLS = "0:13:6"  # frames 0, 6, 12
EYE, TARGET, FOV = (0.4, 0.45, 1.6), (0.3, 0.25, 0.2), 55.0  # the moved camera


def _unavailable(why: str) -> None:
    message = f"{why}; hybridfluid render needs it"
    if os.environ.get("CI"):
        pytest.fail(message)
    pytest.skip(message)


@pytest.fixture(scope="module", autouse=True)
def requirements() -> None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        _unavailable("Playwright is not installed")
    if iio is None:
        _unavailable("imageio is not installed (pip install imageio imageio-ffmpeg)")
    if render._chromium() is None:
        _unavailable("no Chromium (Debian: apt-get install chromium)")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small dam break, 13 frames (0.4 s at 30 fps), written by ``hybridfluid run``."""
    out = tmp_path_factory.mktemp("render") / "run"
    argv = ["run", "dam_break", "--set", "particles=1500", "--seconds", "0.4", "--out"]
    assert cli.main([*argv, str(out), "-q"]) == 0
    assert len(list((out / "frames").glob("frame_*.npz"))) == 13
    return out


def render_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``hybridfluid render ARGV`` through the command's own parser: (exit code, stderr)."""
    parser = argparse.ArgumentParser(prog="hybridfluid render")
    render.add_arguments(parser)
    try:
        code = render.main(parser.parse_args(argv))
    except SystemExit as exc:  # argparse's own usage errors
        code = exc.code
    return code, capsys.readouterr().err


def options(**kw) -> render.RenderOptions:
    """Small pictures; the particles' look unless asked (the camera and colour checks read
    the colour map where each particle projects)."""
    kw.setdefault("look", "particles")
    return render.RenderOptions(width=SIZE[0], height=SIZE[1], **kw)


def read_png(path: Path) -> np.ndarray:
    return iio.imread(path)[..., :3].astype(int)


# --- the camera model, independently ---------------------------------------------------------


def project(x: np.ndarray, camera: dict, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and depths (N,) of world points seen by ``camera`` (eye,
    target, vertical fov in degrees; up = +y; three.js' PerspectiveCamera)."""
    eye, target = np.array(camera["eye"]), np.array(camera["target"])
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross([0.0, 1.0, 0.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    rel = np.asarray(x, float) - eye
    xc, yc, depth = rel @ right, rel @ up, -(rel @ back)
    f = 1.0 / math.tan(math.radians(camera["fov"]) / 2)
    w, h = size
    px = (f * h / w * xc / depth + 1) / 2 * w
    py = (1 - f * yc / depth) / 2 * h
    return np.stack([px, py], axis=1), depth


def fluid_coloured(img: np.ndarray) -> np.ndarray:
    """Pixels of the speed colour map's blues (the box, grid and background are near grey)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (b > r + 40) & (b >= g)


def check_picture(img: np.ndarray, x: np.ndarray, camera: dict, spacing: float) -> None:
    """The fluid's colours where the particles project, background around them."""
    h, w = img.shape[:2]
    assert (w, h) == SIZE
    centres, depth = project(x, camera, SIZE)
    assert (depth > 0).all()
    f = 1.0 / math.tan(math.radians(camera["fov"]) / 2)
    radius = np.maximum(0.5 * spacing * f * h / depth, 1.5) / 2  # the shader's point size / 2
    mask = np.zeros((h, w), bool)
    yy, xx = np.mgrid[0:h, 0:w]
    for (cx, cy), r in zip(centres, radius + 1.5, strict=True):
        x0, x1 = max(int(cx - r), 0), min(int(cx + r) + 2, w)
        y0, y1 = max(int(cy - r), 0), min(int(cy + r) + 2, h)
        if x0 < x1 and y0 < y1:
            d2 = (xx[y0:y1, x0:x1] + 0.5 - cx) ** 2 + (yy[y0:y1, x0:x1] + 0.5 - cy) ** 2
            mask[y0:y1, x0:x1] |= d2 <= r * r
    fluid = fluid_coloured(img)
    assert fluid.sum() > 0.3 * mask.sum(), "too little of the fluid is drawn"
    stray = (fluid & ~mask).sum()
    assert stray <= 1e-3 * fluid.sum(), f"{stray} fluid-coloured pixels where no particle is"
    inside = (centres[:, 0] >= 0) & (centres[:, 0] < w) & (centres[:, 1] >= 0) & (centres[:, 1] < h)
    ix, iy = centres[inside].astype(int).T
    # a particle's centre shows it or one in front of it (fast ones in the map's white)
    background = (img == BACKGROUND).all(axis=-1)
    assert not background[iy, ix].any(), "background where particles are"
    assert background[~mask].mean() > 0.3, "the background is missing around the fluid"


# --- stills ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stills(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("stills")
    summary = render.render(run_dir, out, options=options(), frames=STILLS, quiet=True)
    return out, summary


def test_stills_show_the_fluid_where_it_projects(run_dir: Path, stills) -> None:
    out, summary = stills
    run = render.load_run(run_dir)
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == ["frame_000000.png", "frame_000006.png", "frame_000012.png"]
    assert summary["rendered"] == 3 and summary["skipped"] == 0
    for name in names:
        frame = read_frame(run_dir / "frames" / name.replace(".png", ".npz"))
        check_picture(read_png(out / name), frame.x, summary["camera"], run.spacing)
    # the fluid moved between the frames, and so did the picture
    assert np.abs(read_png(out / names[0]) - read_png(out / names[-1])).mean() > 1.0


def test_default_camera_is_the_viewers_framing_of_the_box(run_dir: Path, stills) -> None:
    camera = stills[1]["camera"]
    run = render.load_run(run_dir)
    np.testing.assert_allclose(camera["target"], run.centre, atol=1e-9)
    assert camera["fov"] == 40
    view = np.array(camera["eye"]) - run.centre
    front = np.array([0.3, 0.45, 1.0])  # render.js frame(): from the front, above, right
    np.testing.assert_allclose(
        view / np.linalg.norm(view), front / np.linalg.norm(front), atol=1e-6
    )
    corners = np.array(
        [
            [a, b, c]
            for a in (run.lo[0], run.hi[0])
            for b in (run.lo[1], run.hi[1])
            for c in (run.lo[2], run.hi[2])
        ]
    )
    px, _ = project(corners, camera, SIZE)
    margin = np.minimum(px, np.array(SIZE) - px)  # distance of each corner to the borders
    assert (margin > 0).all(), "the box is not all in the picture"
    assert margin.min() < 0.1 * SIZE[1], "the box does not fill the picture"


def test_moving_the_camera_moves_the_picture(run_dir: Path, stills, tmp_path: Path) -> None:
    camera = render.Camera(eye=EYE, target=TARGET, fov=FOV)
    summary = render.render(
        run_dir, tmp_path, options=options(camera=camera), frames="6", quiet=True
    )
    used = summary["camera"]  # (through the orbit controls' spherical coordinates: ~1e-16 off)
    np.testing.assert_allclose(used["eye"], EYE, atol=1e-12)
    np.testing.assert_allclose(used["target"], TARGET, atol=1e-12)
    assert used["fov"] == FOV
    moved = read_png(tmp_path / "frame_000006.png")
    frame = read_frame(run_dir / "frames" / "frame_000006.npz")
    check_picture(moved, frame.x, summary["camera"], render.load_run(run_dir).spacing)
    assert np.abs(moved - read_png(stills[0] / "frame_000006.png")).mean() > 5.0


def test_a_frame_drawn_alone_equals_the_same_frame_in_a_batch(
    run_dir: Path, stills, tmp_path: Path
) -> None:
    """Each screenshot shows its own frame, not the one drawn before it."""
    render.render(run_dir, tmp_path, options=options(), frames="6", quiet=True)
    alone = read_png(tmp_path / "frame_000006.png")
    np.testing.assert_array_equal(alone, read_png(stills[0] / "frame_000006.png"))


# --- obstacles and periodic axes -------------------------------------------------------------

OBSTACLES = [
    {"shape": "box", "lo": [0.9, 0.0, 0.1], "hi": [1.2, 0.25, 0.3]},
    {"shape": "sphere", "center": [0.6, 0.15, 0.2], "radius": 0.1},
]


@pytest.fixture(scope="module")
def obstacle_run(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The dam break's run folder with a box and a sphere obstacle and a periodic z axis
    written into its scene.toml (what render reads of a scene: the fluid's frames are the
    plain dam break's, which leave the obstacles' places empty at frame 0)."""
    import tomli_w

    folder = tmp_path_factory.mktemp("obstacle_run") / "run"
    shutil.copytree(run_dir, folder)
    scene = tomllib.loads((folder / "scene.toml").read_text(encoding="utf-8"))
    scene["obstacle"] = OBSTACLES
    scene["domain"]["periodic"] = ["z"]
    (folder / "scene.toml").write_text(tomli_w.dumps(scene), encoding="utf-8")
    return folder


def test_obstacles_are_drawn_where_they_are(obstacle_run: Path, stills, tmp_path: Path) -> None:
    run = render.load_run(obstacle_run)
    assert list(run.obstacles) == OBSTACLES and run.periodic == (False, False, True)
    with render.StillRenderer(width=SIZE[0], height=SIZE[1]) as page:
        used = page.setup(run, color_by="speed", camera=render.Camera())
        assert used["obstacles"] == 2
        drawn = page.page.evaluate("hfStill.sceneObjects()")
    box, sphere = drawn["obstacles"]
    assert box["geometry"] == "BoxGeometry" and sphere["geometry"] == "SphereGeometry"
    np.testing.assert_allclose(box["bounds"]["min"], OBSTACLES[0]["lo"], atol=1e-6)
    np.testing.assert_allclose(box["bounds"]["max"], OBSTACLES[0]["hi"], atol=1e-6)
    np.testing.assert_allclose(sphere["position"], OBSTACLES[1]["center"], atol=1e-9)
    assert sphere["parameters"]["radius"] == pytest.approx(0.1)
    # the faces across z wrap around: their 8 edges dashed, the 4 along z solid
    assert {(b["name"], b["dashed"], b["segments"]) for b in drawn["box"]} == {
        ("walls", False, 4),
        ("periodic", True, 8),
    }

    summary = render.render(obstacle_run, tmp_path, options=options(), frames="0", quiet=True)
    assert summary["camera"] == stills[1]["camera"]  # the same default framing
    img = read_png(tmp_path / "frame_000000.png")
    plain = read_png(stills[0] / "frame_000000.png")
    # the centres of the box's top face (lit from above) and of the sphere
    centres = np.array([[1.05, 0.25, 0.2], OBSTACLES[1]["center"]])
    px, _ = project(centres, summary["camera"], SIZE)
    for (x, y), name in zip(px.round().astype(int), ("box", "sphere"), strict=True):
        patch = img[y - 2 : y + 3, x - 2 : x + 3].reshape(-1, 3)
        grey = (patch.max(axis=1) - patch.min(axis=1) < 30) & (patch.mean(axis=1) > 60)
        assert grey.all(), f"the {name} is not drawn grey at {x, y}: {patch.tolist()}"
        before = plain[y - 2 : y + 3, x - 2 : x + 3].reshape(-1, 3)
        assert (before.mean(axis=1) < 50).all(), f"{name}: {before.tolist()} without it"
    assert np.abs(img - plain).mean() > 0.5  # and the dashed edges differ from the plain box
    # the surface look draws the same solids (its scene pass), here clear of the water
    surface = tmp_path / "surface"
    render.render(obstacle_run, surface, options=options(look="surface"), frames="0", quiet=True)
    water = read_png(surface / "frame_000000.png")
    for x, y in px.round().astype(int):
        np.testing.assert_array_equal(
            water[y - 2 : y + 3, x - 2 : x + 3], img[y - 2 : y + 3, x - 2 : x + 3]
        )


# --- the movie ------------------------------------------------------------------------------------


def water_pixels(img: np.ndarray) -> np.ndarray:
    """The surface look's water: blue-green, brighter than the background (surface.js)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return (b > r + 15) & (g > r + 10) & (img.sum(axis=-1) > BACKGROUND.sum() + 40)


def test_surface_look_writes_stills_and_an_mp4(
    run_dir: Path, stills, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--look surface`` (the default): water where the particles project, not beads; the
    stills and the movie's frames are the same pictures."""
    size = ["--width", str(SIZE[0]), "--height", str(SIZE[1])]
    out = tmp_path / "stills"
    code, err = render_cli([str(run_dir), "--out", str(out), "--frames", "0:13:12", *size], capsys)
    assert code == 0, err
    assert json.loads((out / "render.json").read_text())["look"] == "surface"
    run = render.load_run(run_dir)
    camera = stills[1]["camera"]
    for index in (0, 12):
        img = read_png(out / f"frame_{index:06d}.png")
        beads = read_png(stills[0] / f"frame_{index:06d}.png")
        centres, _ = project(read_frame(run.frames[index][1]).x, camera, SIZE)
        ix, iy = np.clip(centres.round().astype(int), 0, np.array(SIZE) - 1).T
        water = water_pixels(img)
        assert water[iy, ix].mean() > 0.8, "no water where the particles are"
        # away from the fluid the picture is the particles' picture (the same scene)
        far = ~water & ~fluid_coloured(beads)
        assert np.abs(img[far] - beads[far]).mean() < 2.0
        assert np.abs(img - beads).mean() > 1.0, "the surface looks like the beads"
    movie = tmp_path / "surface.mp4"
    code, err = render_cli(
        [str(run_dir), "--out", str(movie), "--frames", "0:13:12", "--look", "surface", *size],
        capsys,
    )
    assert code == 0, err
    reader = iio2.get_reader(movie, format="FFMPEG")
    meta = reader.get_meta_data()
    frames = [np.asarray(f)[..., :3].astype(int) for f in reader]
    reader.close()
    assert tuple(meta["size"]) == SIZE and len(frames) == 2
    for frame, index in zip(frames, (0, 12), strict=True):
        assert np.abs(frame - read_png(out / f"frame_{index:06d}.png")).mean() < 4.0


def test_mp4_has_the_frames_size_and_codec(
    run_dir: Path, stills, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    movie = tmp_path / "movie.mp4"
    code, err = render_cli(
        [
            str(run_dir),
            "--out",
            str(movie),
            "--frames",
            STILLS,
            "--width",
            str(SIZE[0]),
            "--height",
            str(SIZE[1]),
            "--fps",
            "12",
            "--look",
            "particles",
        ],
        capsys,
    )
    assert code == 0, err
    assert "3 frame(s) rendered" in err
    assert [p.name for p in tmp_path.iterdir()] == ["movie.mp4"]  # no temporary file left
    reader = iio2.get_reader(movie, format="FFMPEG")
    meta = reader.get_meta_data()
    frames = [np.asarray(f)[..., :3].astype(int) for f in reader]
    reader.close()
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p"), meta
    assert meta["fps"] == 12 and tuple(meta["size"]) == SIZE
    assert len(frames) == 3
    # each movie frame is its still (H.264 is lossy: close, not equal), in order
    pngs = [read_png(stills[0] / f"frame_{i:06d}.png") for i in (0, 6, 12)]
    for k, frame in enumerate(frames):
        errors = [np.abs(frame - png).mean() for png in pngs]
        assert frame.shape == (SIZE[1], SIZE[0], 3)
        assert errors[k] < 4.0 and np.argmin(errors) == k, errors


def test_mp4_uses_the_runs_fps_and_refuses_to_replace_without_overwrite(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    movie = tmp_path / "movie.mp4"
    args = [
        str(run_dir),
        "--out",
        str(movie),
        "--frames",
        "0:2",
        "--width",
        "64",
        "--height",
        "48",
        "-q",
    ]
    assert render_cli(args, capsys)[0] == 0
    reader = iio2.get_reader(movie, format="FFMPEG")
    meta = reader.get_meta_data()
    reader.close()
    assert meta["fps"] == json.loads((run_dir / "manifest.json").read_text())["fps"] == 30
    before = movie.stat().st_mtime_ns
    code, err = render_cli(args, capsys)
    assert code == 2 and "--overwrite" in err and movie.stat().st_mtime_ns == before
    assert render_cli([*args, "--overwrite"], capsys)[0] == 0
    assert movie.stat().st_mtime_ns != before


# --- reruns -------------------------------------------------------------------------------------


def mtimes(folder: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in sorted(folder.glob("frame_*.png"))}


def test_a_rerun_skips_finished_stills_and_changed_options_draw_again(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "stills"
    base = [str(run_dir), "--out", str(out), "--width", "64", "--height", "48"]
    base += ["--look", "particles"]  # (the colour mode changes the particles' picture)
    assert render_cli([*base, "--frames", "0:2"], capsys)[0] == 0
    first = mtimes(out)
    assert list(first) == ["frame_000000.png", "frame_000001.png"]
    record = json.loads((out / "render.json").read_text())
    assert record["width"] == 64 and record["color_by"] == "speed"
    assert record["look"] == "particles"

    code, err = render_cli([*base, "--frames", "0:2"], capsys)  # nothing to do
    assert code == 0 and mtimes(out) == first
    assert "0 frame(s) rendered" in err and "2 already there" in err

    assert render_cli([*base, "--frames", "0:3"], capsys)[0] == 0  # one more frame
    grown = mtimes(out)
    assert {k: grown[k] for k in first} == first and "frame_000002.png" in grown

    old_pixels = read_png(out / "frame_000000.png")
    code, err = render_cli([*base, "--frames", "0:1", "--color-by", "density"], capsys)
    assert code == 0 and "options changed" in err
    # every PNG of the old options is gone: frames 1, 2 would not match the new record
    assert list(mtimes(out)) == ["frame_000000.png"]
    assert mtimes(out)["frame_000000.png"] != first["frame_000000.png"]
    assert np.abs(read_png(out / "frame_000000.png") - old_pixels).sum() > 0
    assert json.loads((out / "render.json").read_text())["color_by"] == "density"

    before = mtimes(out)
    args = [*base, "--frames", "0:1", "--color-by", "density", "--overwrite", "-q"]
    assert render_cli(args, capsys)[0] == 0
    assert mtimes(out)["frame_000000.png"] != before["frame_000000.png"]


def test_a_killed_render_leaves_whole_pngs_and_the_rerun_finishes(
    run_dir: Path, tmp_path: Path
) -> None:
    out = tmp_path / "stills"
    # full size (slower frames), in its own process group: the kill takes Chromium with it
    proc = subprocess.Popen(
        [sys.executable, "-m", "hybridfluid.render", str(run_dir), "--out", str(out), "-q"],
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 90
        while len(list(out.glob("frame_*.png"))) < 3 and proc.poll() is None:
            assert time.monotonic() < deadline, "the render did not start"
            time.sleep(0.01)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    done = sorted(out.glob("frame_*.png"))
    assert len(done) >= 3
    for path in done:  # whole files only: each decodes, at the size asked for
        assert iio.imread(path).shape[:2] == (720, 1280)
    summary = render.render(run_dir, out, quiet=True)
    assert summary["skipped"] == len(done) and summary["rendered"] == 13 - len(done)
    assert len(list(out.glob("frame_*.png"))) == 13
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


# --- errors --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--camera-eye", "1,2"], "--camera-eye"),
        (["--camera-eye", "1,2,nan"], "--camera-eye"),
        (["--camera-target", "a,b,c"], "--camera-target"),
        (["--camera-eye", "1,1,1", "--camera-target", "1,1,1"], "on the target"),
        (["--camera-eye", "0.8,3,0.2"], "straight down"),
        (["--fov", "0"], "--fov"),
        (["--frames", "0:100"], "--frames"),
        (["--frames", "13"], "--frames"),
        (["--frames", "5:2"], "--frames"),
        (["--frames", "0:10:0"], "--frames"),
        (["--frames", "x"], "--frames"),
        (["--color-by", "temperature"], "--color-by"),
        (["--look", "beads"], "--look"),
        (["--color-range", "1,1"], "--color-range"),
        (["--width", "8"], "--width"),
        (["--width", "abc"], "--width"),
        (["--fps", "24"], "--fps"),  # stills have no frame rate
    ],
)
def test_bad_options_exit_2_naming_the_option(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], args, named
) -> None:
    out = tmp_path / "stills"
    code, err = render_cli([str(run_dir), "--out", str(out), *args], capsys)
    assert code == 2 and named in err, err
    assert not out.exists()  # refused before anything was written


@pytest.mark.parametrize(
    ("out_name", "args", "named"),
    [
        ("movie.mp4", ["--width", "401"], "--width 401: an MP4"),
        ("movie.mp4", ["--height", "241"], "--height 241: an MP4"),
        ("movie.mp4", ["--fps", "-1"], "--fps"),
        ("movie.avi", [], "--out"),
    ],
)
def test_bad_movie_options_exit_2(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], out_name, args, named
) -> None:
    code, err = render_cli([str(run_dir), "--out", str(tmp_path / out_name), *args], capsys)
    assert code == 2 and named in err, err
    assert not list(tmp_path.iterdir())


def test_bad_run_folders_exit_2(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = str(tmp_path / "out")
    no_frames = tmp_path / "no_frames"
    (no_frames / "frames").mkdir(parents=True)
    shutil.copy(run_dir / "scene.toml", no_frames / "scene.toml")
    cases = [
        (tmp_path / "missing", "no such folder"),
        (tmp_path, "is not a run folder"),
        (no_frames, "has no frames"),
    ]
    bad_obstacle = tmp_path / "bad_obstacle"
    shutil.copytree(run_dir, bad_obstacle)
    with (bad_obstacle / "scene.toml").open("a", encoding="utf-8") as f:
        f.write('\n[[obstacle]]\nshape = "sphere"\ncenter = [0.5, 0.5, 0.2]\nradius = -1.0\n')
    cases.append((bad_obstacle, "obstacles[0].radius"))
    # a scene.toml nested too deeply, or not UTF-8: tracebacks once (issue 12)
    for name, text, message in (
        ("nested", b"a = " + b"[" * 100_000, "nested too deeply"),
        ("latin1", b"name = '\xee'\n", "not a UTF-8 text file"),
    ):
        broken = tmp_path / name
        shutil.copytree(run_dir, broken)
        (broken / "scene.toml").write_bytes(text)
        cases.append((broken, message))
    for folder, message in cases:
        code, err = render_cli([str(folder), "--out", out], capsys)
        assert code == 2 and "RUN_DIR" in err and message in err, err
        assert err.count("\n") == 1 and "Traceback" not in err, err


def test_a_folder_of_other_pngs_is_not_overwritten(
    run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "frame_000000.png").write_bytes(b"someone else's")
    code, err = render_cli([str(run_dir), "--out", str(tmp_path), "--frames", "0"], capsys)
    assert code == 2 and "--overwrite" in err
    assert (tmp_path / "frame_000000.png").read_bytes() == b"someone else's"
