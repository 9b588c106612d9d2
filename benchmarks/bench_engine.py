"""Engine benchmark: ms per full substep and particle-steps/s at a few particle counts.

Usage: ``python benchmarks/bench_engine.py [--sizes 10000,50000,100000] [--seconds 3]
[--precision f32]``. Set ``NUMBA_NUM_THREADS`` to fix the thread count.
"""

from __future__ import annotations

import argparse
import sys

from hybridfluid.bench import format_table, run_engine_bench


def _sizes(text: str) -> tuple[int, ...]:
    """'10000,50000' or '10k,50k' -> (10000, 50000)."""
    out = []
    for part in text.split(","):
        part = part.strip().lower()
        scale = 1
        if part.endswith("k"):
            part, scale = part[:-1], 1000
        elif part.endswith("m"):
            part, scale = part[:-1], 1_000_000
        out.append(int(float(part) * scale))
    return tuple(out)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=_sizes, default=(10_000, 50_000, 100_000))
    ap.add_argument("--seconds", type=float, default=3.0, help="timed seconds per size")
    ap.add_argument("--precision", choices=("f32", "f64"), default="f32")
    ap.add_argument("--scene", default="dam_break")
    args = ap.parse_args(argv)
    rows = run_engine_bench(
        args.sizes,
        scene=args.scene,
        precision=args.precision,
        seconds=args.seconds,
        progress=lambda line: print(line, file=sys.stderr, flush=True),
    )
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
