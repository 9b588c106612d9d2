"""GPU benchmark of the warp backend: particle-steps/s of the dam break scaled up.

Usage (from the repository root, with the project's environment)::

    python benchmarks/bench_gpu.py                      # 100k, 1M, 4M; WCSPH, PBF, FLIP, accurate
    python benchmarks/bench_gpu.py --sizes 1M --solvers wcsph --stages
    python benchmarks/bench_gpu.py --json out.json      # the rows, also as JSON
    python benchmarks/bench_gpu.py --cpu                # a smoke run on Warp's CPU device

Per solver and size: the built-in ``dam_break`` scene at that particle count (spacing and
h = 2 x spacing derived as for any size; WCSPH with the Tait EOS, PBF with the scene's
4 projections; the accurate solver at its own h = 3 spacings with its boundary particles),
built with ``backend="warp"``; ``--warmup`` substeps untimed (the first
call compiles the kernels for this GPU, or loads them from Warp's cache: its time is
printed apart), then substeps in chunks until ``--seconds`` of wall time, with
``wp.synchronize_device`` before the clock starts and after each chunk. The rate is
particles x substeps / wall seconds, and the real-time factor simulated seconds / wall
seconds (FLIP's steps are several times longer than the SPH solvers'), the substeps
including what the solvers read back each step (the top acceleration and speed). No state
is copied to the host inside the timed region: ``Simulation.step`` leaves it on the device.

``--stages`` adds a second, separate pass that synchronises around every backend stage and
prints the milliseconds each takes per substep (slower than the timed pass: it serialises).

The issue's target: >= 3e8 particle-steps/s at 1M particles (WCSPH) on one H100. On a
machine without CUDA the script says so and exits 0 (``--cpu`` runs a few thousand
particles on Warp's CPU device instead, single-threaded: a check that it runs, not a
speed).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict

TARGET = 3e8
"""particle-steps/s at 1M particles (WCSPH) on one H100."""

BACKEND_STAGES = ("begin", "bin", "pressure", "max_accel2", "max_speed2", "speed_check", "finish")
"""The backend's shared stages; each method's own (density, forces, project, ...) are the
public methods of its ``Stages`` (``sim._solver.stages``), timed too."""


def _time_steps(sim, wp, device, seconds: float, chunk: int) -> tuple[int, float]:
    """Substeps in chunks until ``seconds`` of wall time: (substeps, wall seconds)."""
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    steps = 0
    while True:
        sim.step(chunk)
        wp.synchronize_device(device)
        steps += chunk
        elapsed = time.perf_counter() - t0
        if elapsed >= seconds:
            return steps, elapsed


def _stage_times(sim, wp, device, steps: int) -> dict[str, float]:
    """Milliseconds per substep of each stage (the backend's shared ones and the method's
    own), synchronising around each."""
    stages = sim._solver.stages
    own = [n for n in dir(stages) if not n.startswith("_") and callable(getattr(stages, n))]
    targets = [(sim._backend, n) for n in BACKEND_STAGES] + [(stages, n) for n in own]
    acc: dict[str, float] = defaultdict(float)
    for obj, name in targets:
        fn = getattr(obj, name)
        key = name if obj is sim._backend else f"{sim.params.solver}.{name}"

        def timed(*args, _fn=fn, _name=key, **kwargs):
            wp.synchronize_device(device)
            t = time.perf_counter()
            out = _fn(*args, **kwargs)
            wp.synchronize_device(device)
            acc[_name] += time.perf_counter() - t
            return out

        setattr(obj, name, timed)  # an instance attribute over the method
    try:
        sim.step(steps)
    finally:
        for obj, name in targets:
            delattr(obj, name)
    return {k: 1e3 * v / steps for k, v in acc.items() if v > 0}


def bench(n: int, solver: str, args, wp) -> dict:
    import hybridfluid as hf

    t0 = time.perf_counter()
    sim = hf.Simulation(hf.load_scene("dam_break", particles=n, solver=solver), backend="warp")
    device = sim._backend.device
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.step(args.warmup)
    wp.synchronize_device(device)
    warm = time.perf_counter() - t0
    t_sim0 = sim.time
    steps, wall = _time_steps(sim, wp, device, args.seconds, args.chunk)
    mean_err, max_err = sim.density_error()
    row = {
        "solver": solver,
        "particles": sim.n,
        "device": str(device),
        "build_s": round(build, 3),
        "warmup_s": round(warm, 3),
        "substeps": steps,
        "wall_s": round(wall, 4),
        "ms_per_substep": round(1e3 * wall / steps, 4),
        "particle_steps_per_s": sim.n * steps / wall,
        "sim_seconds": sim.time - t_sim0,
        "density_error_mean": mean_err,
        "density_error_max": max_err,
    }
    if args.stages:
        row["stages_ms"] = {k: round(v, 4) for k, v in _stage_times(sim, wp, device, 10).items()}
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default=None, help="particle counts (default 100k,1M,4M)")
    ap.add_argument(
        "--solvers",
        default="wcsph,pbf,flip,accurate",
        help="comma-separated (default all four)",
    )
    ap.add_argument("--seconds", type=float, default=2.0, help="timed wall seconds per case")
    ap.add_argument("--warmup", type=int, default=5, help="untimed substeps first")
    ap.add_argument("--chunk", type=int, default=10, help="substeps per timed chunk")
    ap.add_argument("--stages", action="store_true", help="also time each stage")
    ap.add_argument("--cpu", action="store_true", help="smoke run on Warp's CPU device")
    ap.add_argument("--json", default=None, help="write the rows to this file")
    args = ap.parse_args(argv)
    from hybridfluid.bench import parse_sizes

    try:
        import warp as wp
    except ImportError:
        print("warp-lang is not installed (pip install warp-lang): nothing to benchmark")
        return 0
    if hasattr(wp.config, "log_level"):
        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    wp.init()
    if args.cpu:
        os.environ["HYBRIDFLUID_WARP_DEVICE"] = "cpu"
        sizes = list(parse_sizes(args.sizes or "2k"))
        args.seconds = min(args.seconds, 1.0)
        args.chunk = min(args.chunk, 2)
        args.warmup = min(args.warmup, 2)
    elif not wp.is_cuda_available():
        print(
            "no CUDA device: Warp sees only its CPU device, so there is no GPU to benchmark "
            "(run this on a machine with an NVIDIA GPU, or add --cpu for a smoke run)"
        )
        return 0
    else:
        sizes = list(parse_sizes(args.sizes or "100k,1M,4M"))
        dev = wp.get_device("cuda")
        print(f"device: {dev.name} ({dev.arch}), warp {wp.__version__}", flush=True)
    rows = []
    for solver in [s.strip() for s in args.solvers.split(",") if s.strip()]:
        for n in sizes:
            row = bench(n, solver, args, wp)
            rows.append(row)
            print(
                f"{solver:6s} {row['particles']:>9,d} particles: "
                f"{row['particle_steps_per_s']:.3g} particle-steps/s, real-time factor "
                f"{row['sim_seconds'] / row['wall_s']:.3g} "
                f"({row['ms_per_substep']:.3f} ms/substep, {row['substeps']} substeps in "
                f"{row['wall_s']:.2f} s; warm-up {row['warmup_s']:.1f} s, build "
                f"{row['build_s']:.1f} s; density error mean {row['density_error_mean']:.2%} "
                f"max {row['density_error_max']:.2%})",
                flush=True,
            )
            if "stages_ms" in row:
                parts = ", ".join(f"{k} {v:.3f}" for k, v in row["stages_ms"].items())
                print(f"         stages, ms per substep: {parts}", flush=True)
    at_1m = [r for r in rows if r["solver"] == "wcsph" and 0.9e6 <= r["particles"] <= 1.1e6]
    if at_1m and not args.cpu:
        rate = at_1m[0]["particle_steps_per_s"]
        verdict = "met" if rate >= TARGET else "NOT met"
        print(f"target >= {TARGET:.0e} particle-steps/s at 1M (WCSPH): {verdict} ({rate:.3g})")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
