"""The viewer's two looks, timed in headless Chromium: frames drawn per second and each pass of
the water surface, at a few particle counts.

Usage: ``python benchmarks/bench_look.py [--sizes 20000,50000] [--frames 10] [--width 1280]
[--height 800] [--scene dam_break] [--scale S]``.

The page is the render command's (``render.html``: the viewer's ``FluidView`` without the
server), in Debian's Chromium with the render's flags (software WebGL: SwiftShader, unless
the machine's Chromium is told otherwise), at ``--width`` x ``--height``, device scale 1. The
particles are the scene's initial ones at each size (``scenes.resolve``: the dam break's
column, seen whole by the viewer's default camera). For each size and look,
``FluidView.profile(frames)`` draws ``--frames`` forced frames, each synchronised by a
one-pixel read of the screen before and after (Chromium's ``gl.finish()`` does not wait for
its GPU process), and gives the median frame time; for the surface also the median time of
each pass, each closed by the same read: **scene** (the floor, box and obstacles into their
target and onto the screen), **depth** (the spheres' depth), **smoothing** (the narrow-range
filter's iterations), **thickness**, **composite** (the shading to the screen, the spray
drawn over it), and the **spray search** (``markSpray``, JavaScript on the CPU, once per
frame received, not part of the frame time). The reads
themselves cost a little (part of every figure). ``--scale`` sets the surface targets'
resolution (default: the live viewer's, 0.5 on software WebGL and 1 on hardware; ``hybridfluid
render`` uses 1).

Prints one row per size and look, and the machine's load (``/proc/loadavg``) before and after:
other processes on the cores make every figure larger.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from hybridfluid.render.options import Camera
from hybridfluid.render.page import StillRenderer
from hybridfluid.render.run_folder import RunInfo
from hybridfluid.scenes import load_scene, resolve
from hybridfluid.viewer.protocol import obstacle_info

PASSES = ("scene", "depth", "smoothing", "thickness", "composite", "spray search (CPU)")


def scene_run(name: str, n: int) -> tuple[RunInfo, np.ndarray]:
    """The scene's box and obstacles as the render page takes them, and its initial particles."""
    scene = load_scene(name, particles=n)
    resolved = resolve(scene)
    run = RunInfo(
        run_dir=Path("."),
        frames=[],
        lo=tuple(scene.domain_lo),
        hi=tuple(scene.domain_hi),
        spacing=resolved.spacing,
        fps=None,
        identity={},
        obstacles=tuple(obstacle_info(scene.obstacles)),
        periodic=tuple(scene.periodic),
    )
    return run, np.asarray(resolved.positions, dtype=np.float32)


def load() -> str:
    with open("/proc/loadavg", encoding="ascii") as f:
        return " ".join(f.read().split()[:3])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="20000,50000")
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=800)
    parser.add_argument("--scene", default="dam_break")
    parser.add_argument("--scale", type=float, default=None)
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    print(f"load before: {load()} ({os.cpu_count()} cores)")
    rows = []
    with StillRenderer(width=args.width, height=args.height) as page:
        for n in sizes:
            run, x = scene_run(args.scene, n)
            colour = np.zeros(len(x), np.float32)
            for look in ("particles", "surface"):
                page.setup(run, color_by="speed", camera=Camera(), look=look)
                scale = args.scale
                if scale is None:  # the live viewer's (render.js: 0.5 on software WebGL)
                    scale = page.page.evaluate("hfStill.view().software ? 0.5 : 1")
                page.page.evaluate(f"hfStill.view().surface.setScale({scale})")
                page.draw(x, colour)  # the first draw compiles the shaders
                page.page.evaluate("hfStill.view().profile(2)")
                t0 = time.perf_counter()
                prof = page.page.evaluate(f"hfStill.view().profile({args.frames})")
                wall = time.perf_counter() - t0
                scale = page.page.evaluate("hfStill.view().surface?.scale ?? null")
                rows.append((len(x), look, prof, wall, scale))
                if look == "surface":  # the spray's search, on the CPU, once per new frame
                    spray_ms, _sprayed = page.page.evaluate(
                        """(k) => { const v = hfStill.view(), s = v.surface; let c = 0;
                        const t = performance.now();
                        for (let i = 0; i < k; i++) {
                            c = s.markSpray(v.positions, v.n, v.sprayFlags, v.box);
                        }
                        return [(performance.now() - t) / k, c]; }""",
                        5,
                    )
                    prof.setdefault("passes", {})["spray search (CPU)"] = spray_ms
                passes = prof.get("passes") or {}
                extra = "  ".join(f"{p} {passes[p]:6.1f}" for p in PASSES if p in passes)
                print(
                    f"{len(x):>7} {look:>9}: {prof['ms']:7.1f} ms/frame = "
                    f"{1000 / prof['ms']:5.1f} frames/s"
                    + (f"  (targets at {scale:g} of {args.width}x{args.height}) " if extra else "")
                    + (f"\n{'':>19}ms per pass: {extra}" if extra else ""),
                    flush=True,
                )
        renderer = page.page.evaluate("hfStill.view().rendererName")
    print(f"load after: {load()}")
    print(f"WebGL renderer: {renderer}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
