"""Engine benchmark: wall time of full substeps of the scene's solver (WCSPH: bin, density,
pressure, forces, integrate; PBF: predict and bin, the projections, XSPH) and the finish, at a
few particle counts, robust to a shared, noisy machine.

Each size is warmed up first (the compile and the dam break's first ~100 steps are not
timed), then timed in chunks of substeps. Per chunk, the whole machine's CPU use is read from
/proc/stat and the process's own from :func:`os.times`; their difference is the load of other
processes. The result is the median of the chunks with little foreign load, or of all chunks
when none qualify (``foreign_load`` then says how loaded they were).
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["BenchRow", "format_table", "run_engine_bench"]

# A chunk counts as quiet when other processes used less than this fraction of the machine.
QUIET = 0.10
# Untimed substeps after the compile: the dam break starts moving and the caches settle.
WARMUP_STEPS = 100
# Target wall time of one timed chunk, s (long enough for /proc/stat's 10 ms ticks).
CHUNK_SECONDS = 0.25


@dataclass(frozen=True)
class BenchRow:
    """One size's result: ``neighbours`` is the mean neighbour count after the warm-up,
    ``ms_per_step`` the median over the kept chunks, ``steps`` the substeps timed in all
    chunks, ``foreign_load`` the mean fraction of the machine's CPU that other processes used
    during the kept chunks."""

    particles: int
    neighbours: float
    ms_per_step: float
    particle_steps_per_s: float
    steps: int
    foreign_load: float


def _machine_cpu() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine so far, from /proc/stat's 'cpu' line;
    (nan, nan) where /proc/stat cannot be read."""
    try:
        with open("/proc/stat", encoding="ascii") as fh:
            fields = fh.readline().split()
    except OSError:
        return float("nan"), float("nan")
    # user nice system idle iowait irq softirq steal (guest is already counted in user)
    ticks = [int(v) for v in fields[1:9]]
    hz = os.sysconf("SC_CLK_TCK")
    total = sum(ticks)
    idle = ticks[3] + ticks[4]
    return (total - idle) / hz, total / hz


def _own_cpu() -> float:
    """CPU seconds used by this process (all its threads) so far."""
    t = os.times()
    return t.user + t.system


def timed_chunk(sim, k: int) -> tuple[float, float]:
    """Run ``k`` substeps; returns (wall seconds, foreign load fraction)."""
    busy0, total0 = _machine_cpu()
    own0 = _own_cpu()
    t0 = time.perf_counter()
    sim.step(k)
    wall = time.perf_counter() - t0
    own1 = _own_cpu()
    busy1, total1 = _machine_cpu()
    total = total1 - total0
    if not total > 0:  # no /proc/stat, or a chunk shorter than one tick
        return wall, 0.0
    foreign = max(0.0, (busy1 - busy0) - (own1 - own0)) / total
    return wall, min(foreign, 1.0)


def _bench_one(
    n: int,
    scene: str,
    precision: str,
    seconds: float,
    overrides: dict[str, Any],
    say: Callable[[str], None],
) -> BenchRow:
    import hybridfluid

    sim = hybridfluid.Simulation(
        hybridfluid.load_scene(scene, **overrides, particles=n), precision=precision
    )
    n_real = sim.n
    say(f"{n_real} particles: compiling and warming up ({WARMUP_STEPS} steps)")
    sim.step(2)  # compile (or load from the cache) every kernel
    t0 = time.perf_counter()
    sim.step(WARMUP_STEPS)
    per_step = (time.perf_counter() - t0) / WARMUP_STEPS
    # counted here, at the same simulated time whatever the speed: the dam break splashes
    # (and loses neighbours) as it runs on
    neighbours = sim.neighbour_count()
    chunks: list[tuple[float, float]] = []  # (seconds per step, foreign load)
    sizes: list[int] = []
    steps = 0
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(chunks) < 3:
        # sized from the fastest step seen so far: a loaded warm-up must not shrink the
        # chunks below what /proc/stat's 10 ms ticks can resolve
        k = max(1, round(CHUNK_SECONDS / max(per_step, 1e-9)))
        wall, foreign = timed_chunk(sim, k)
        chunks.append((wall / k, foreign))
        sizes.append(k)
        steps += k
        per_step = min(per_step, wall / k)
    quiet = [c for c in chunks if c[1] < QUIET]
    kept = quiet or chunks
    ms = 1e3 * statistics.median(c[0] for c in kept)
    load = statistics.fmean(c[1] for c in kept)
    note = "" if quiet else " (no quiet chunk: all kept)"
    say(
        f"{n_real} particles: {ms:.2f} ms/step, {len(kept)}/{len(chunks)} chunks of "
        f"{min(sizes)}-{max(sizes)} steps kept, foreign load {100 * load:.0f} %{note}"
    )
    return BenchRow(
        particles=n_real,
        neighbours=neighbours,
        ms_per_step=ms,
        particle_steps_per_s=n_real * 1e3 / ms,
        steps=steps,
        foreign_load=load,
    )


def run_engine_bench(
    sizes: Sequence[int] = (10_000, 50_000, 100_000),
    *,
    scene: str = "dam_break",
    precision: str = "f32",
    seconds: float = 3.0,
    overrides: dict[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[BenchRow]:
    """Time full substeps of ``scene`` (with ``overrides`` of its parameters, e.g.
    ``{"solver": "wcsph"}``) at each particle count in ``sizes`` for about ``seconds`` each;
    one :class:`BenchRow` per size. ``progress(line)`` gets status lines."""

    def say(line: str) -> None:
        if progress is not None:
            progress(line)

    extra = dict(overrides or {})
    return [_bench_one(int(n), scene, precision, float(seconds), extra, say) for n in sizes]


def _rate(value: float) -> str:
    """A rate with an SI prefix: 5.12e6 -> '5.12 M'."""
    for scale, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(value) >= scale:
            return f"{value / scale:.2f} {prefix}"
    return f"{value:.2f} "


def format_table(rows: Sequence[BenchRow]) -> str:
    """The rows as a plain text table: particles, neighbours, ms/step, particle-steps/s,
    foreign load %."""
    head = ("particles", "neighbours", "ms/step", "particle-steps/s", "foreign load %")
    body = [
        (
            f"{r.particles}",
            f"{r.neighbours:.1f}",
            f"{r.ms_per_step:.2f}",
            _rate(r.particle_steps_per_s),
            f"{100 * r.foreign_load:.0f}",
        )
        for r in rows
    ]
    widths = [max([len(head[i])] + [len(b[i]) for b in body]) for i in range(len(head))]
    lines = ["  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)


def parse_sizes(text: str) -> tuple[int, ...]:
    """Particle counts from ``'10000,50000'`` or ``'10k,1m'`` (k: thousands, m: millions);
    ``ValueError`` naming the text for anything else."""
    out = []
    for part in text.split(","):
        word = part.strip().lower().replace("_", "")
        scale = {"k": 1_000, "m": 1_000_000}.get(word[-1:], 1)
        try:
            number = float(word[:-1] if scale > 1 else word) * scale
        except ValueError:
            number = math.nan
        if not (math.isfinite(number) and number.is_integer() and number >= 1):
            raise ValueError(
                f"{text!r}: expected particle counts >= 1 separated by commas, e.g. "
                f"10000,50000 or 10k,50k"
            )
        out.append(int(number))
    return tuple(out)
