"""Engine benchmark: ms per full substep and particle-steps/s at a few particle counts.

Usage: ``python benchmarks/bench_engine.py [--sizes 10000,50000,100000] [--seconds 3]
[--precision f32]``. Set ``NUMBA_NUM_THREADS`` to fix the thread count.
"""

from __future__ import annotations

import argparse
import sys

from hybridfluid.bench import format_table, parse_sizes, run_engine_bench


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=parse_sizes, default=(10_000, 50_000, 100_000))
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
