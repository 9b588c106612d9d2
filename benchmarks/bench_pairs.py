"""Cost per neighbour pair: each SPH solver's substep time over its fluid neighbour pairs, side
by side in one run, and each solver's ratio to WCSPH's.

Usage: ``python benchmarks/bench_pairs.py [--sizes 10k,30k] [--seconds 3]
[--solvers wcsph,pbf,accurate] [--scene dam_break] [--json FILE]``. For the code a machine
without AVX-512 runs, compile for it: ``NUMBA_CPU_NAME=haswell python benchmarks/...``
(Numba keeps one cache entry per CPU target, so the two do not overwrite each other).

The solvers differ in their support (WCSPH and PBF: h = 2 spacings, ~26 fluid neighbours;
accurate: Wendland at h = 3 spacings, ~92) and in their passes (WCSPH: density and forces;
PBF: its density-constraint iterations; accurate: density, the boundary particles' pressure
and the forces, over fluid and boundary particles), so particle-steps/s does not compare
them. A pair does: ``ns/pair`` is the wall time of one substep over N x (fluid neighbours
per particle), every pass included; ``fluid + boundary`` also counts the accurate solver's
boundary neighbours (its boundary pairs are work that the other solvers' walls do not do).

Timing: every solver gets its own simulation of the same scene and particle count, is warmed
up (the compile and the dam break's first 100 steps untimed), and then the solvers take
turns: each round times a chunk of each (about 0.25 s, the order rotating round by round)
until every solver has been timed for ``--seconds``, at least 5 rounds. The machine's load
by other processes is read per chunk (``hybridfluid.bench.timed_chunk``); the median of
the chunks with under 10 % foreign load is kept (of all chunks, flagged, when none was that
quiet). The neighbour counts are taken after the warm-up.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import asdict, dataclass

SOLVERS = ("wcsph", "pbf", "accurate")


@dataclass
class Row:
    """One solver at one size."""

    solver: str
    particles: int
    boundary_particles: int
    neighbours: float
    """Fluid neighbours per fluid particle (within h, self excluded)."""
    boundary_neighbours: float
    """Boundary particles within h per fluid particle (the accurate solver's)."""
    ms_per_step: float
    chunks_kept: int
    chunks: int
    foreign_load: float

    @property
    def ns_per_pair(self) -> float:
        return 1e6 * self.ms_per_step / (self.particles * self.neighbours)

    @property
    def ns_per_pair_all(self) -> float:
        pairs = self.particles * (self.neighbours + self.boundary_neighbours)
        return 1e6 * self.ms_per_step / pairs


def boundary_neighbours(sim) -> float:
    """Boundary particles within h of each fluid particle, on average (0 without any)."""
    from scipy.spatial import cKDTree

    from hybridfluid.scenes import resolve

    bnd = resolve(sim.scene).boundary
    if bnd.shape[0] == 0:
        return 0.0
    pos = sim.state.pos.T.astype(float)
    counts = cKDTree(bnd).query_ball_point(pos, r=sim.params.smoothing_length, return_length=True)
    return float(counts.mean())


def bench_size(n: int, scene: str, solvers: list[str], seconds: float, say) -> list[Row]:
    import hybridfluid as hf
    from hybridfluid.bench import CHUNK_SECONDS, QUIET, WARMUP_STEPS, timed_chunk
    from hybridfluid.scenes import resolve

    sims = {}
    per_step = {}
    for s in solvers:
        sim = hf.Simulation(hf.load_scene(scene, particles=n, solver=s))
        say(f"{s}, {sim.n} particles: compiling and warming up ({WARMUP_STEPS} steps)")
        sim.step(2)
        t0 = time.perf_counter()
        sim.step(WARMUP_STEPS)
        per_step[s] = (time.perf_counter() - t0) / WARMUP_STEPS
        sims[s] = sim
    nbrs = {s: sims[s].neighbour_count() for s in solvers}
    bnbrs = {s: boundary_neighbours(sims[s]) for s in solvers}
    samples: dict[str, list[tuple[float, float]]] = {s: [] for s in solvers}
    timed = dict.fromkeys(solvers, 0.0)
    rounds = 0
    while rounds < 5 or min(timed.values()) < seconds:
        order = solvers[rounds % len(solvers) :] + solvers[: rounds % len(solvers)]
        for s in order:
            k = max(1, round(CHUNK_SECONDS / max(per_step[s], 1e-9)))
            wall, foreign = timed_chunk(sims[s], k)
            samples[s].append((wall / k, foreign))
            timed[s] += wall
            per_step[s] = min(per_step[s], wall / k)
        rounds += 1
    rows = []
    for s in solvers:
        quiet = [c for c in samples[s] if c[1] < QUIET]
        kept = quiet or samples[s]
        rows.append(
            Row(
                solver=s,
                particles=sims[s].n,
                boundary_particles=int(resolve(sims[s].scene).boundary.shape[0]),
                neighbours=nbrs[s],
                boundary_neighbours=bnbrs[s],
                ms_per_step=1e3 * statistics.median(c[0] for c in kept),
                chunks_kept=len(quiet),
                chunks=len(samples[s]),
                foreign_load=statistics.fmean(c[1] for c in kept),
            )
        )
    say(f"{n}: {rounds} rounds")
    return rows


def cpu_target() -> str:
    """The CPU Numba compiles for: NUMBA_CPU_NAME when set, else the host's."""
    import llvmlite.binding as ll

    host = ll.get_host_cpu_name()
    named = os.environ.get("NUMBA_CPU_NAME")
    return f"{named} (NUMBA_CPU_NAME; host {host})" if named else f"{host} (host)"


def format_table(rows: list[Row]) -> str:
    head = (
        "size",
        "solver",
        "fluid nbrs",
        "bnd nbrs",
        "ms/step",
        "ns/pair",
        "x wcsph",
        "ns/pair fluid+bnd",
        "quiet chunks",
        "foreign %",
    )
    ref = {r.particles: r.ns_per_pair for r in rows if r.solver == "wcsph"}
    body = []
    for r in rows:
        base = ref.get(r.particles)
        body.append(
            (
                f"{r.particles}",
                r.solver,
                f"{r.neighbours:.1f}",
                f"{r.boundary_neighbours:.1f}",
                f"{r.ms_per_step:.2f}",
                f"{r.ns_per_pair:.2f}",
                f"{r.ns_per_pair / base:.2f}" if base else "-",
                f"{r.ns_per_pair_all:.2f}",
                f"{r.chunks_kept}/{r.chunks}",
                f"{100 * r.foreign_load:.0f}",
            )
        )
    widths = [max([len(head[i])] + [len(b[i]) for b in body]) for i in range(len(head))]
    lines = ["  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from hybridfluid.bench import parse_sizes

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="10k,30k")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--solvers", default=",".join(SOLVERS))
    ap.add_argument("--scene", default="dam_break")
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args(argv)
    try:
        sizes = parse_sizes(args.sizes)
    except ValueError as exc:
        ap.error(f"--sizes {exc}")
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    unknown = [s for s in solvers if s not in SOLVERS]
    if unknown or not solvers:
        ap.error(f"--solvers: expected some of {', '.join(SOLVERS)}, got {args.solvers!r}")
    if not args.seconds > 0:
        ap.error("--seconds: expected a number of seconds > 0")

    import numba

    with open("/proc/loadavg") as f:
        load = " ".join(f.read().split()[:3])
    print(
        f"CPU target {cpu_target()}, {numba.config.NUMBA_NUM_THREADS} Numba threads, "
        f"load before {load}",
        flush=True,
    )

    def say(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    rows: list[Row] = []
    for n in sizes:
        rows += bench_size(n, args.scene, solvers, args.seconds, say)
    print(format_table(rows))
    with open("/proc/loadavg") as f:
        load = " ".join(f.read().split()[:3])
    print(f"threading layer {numba.threading_layer()}, load after {load}")
    print(
        "ns/pair: wall ns of one substep (every pass) per fluid neighbour pair; x wcsph: that "
        "over WCSPH's at the same size; fluid+bnd: the boundary neighbours counted too."
    )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump([asdict(r) | {"ns_per_pair": r.ns_per_pair} for r in rows], fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
