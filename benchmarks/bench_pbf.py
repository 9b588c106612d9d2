"""PBF benchmark: the real-time factor of the Position Based Fluids dam break, its density
error once settled, and the velocity RMS of a settled pool.

Usage: ``python benchmarks/bench_pbf.py [--sizes 20000,50000] [--settle 4] [--seconds 3]
[--pool 20000]``. Set ``NUMBA_NUM_THREADS`` to fix the thread count.

Per size (the built-in ``dam_break`` with its defaults: solver 'pbf', time_step 1/240 s,
4 substeps per frame):

* **surge**: the first ``--surge`` simulated seconds from rest, wall time as measured (the
  collapse, where the CFL cap cfl_number h / |v|max shortens the steps): RTF = simulated
  seconds / wall seconds and substeps/s;
* **settled**: after ``--settle`` simulated seconds, substeps timed in chunks for about
  ``--seconds`` of wall time; per chunk the machine's CPU use by other processes is read
  from /proc/stat (as ``hybridfluid bench`` does), the median of the quiet chunks is kept
  (all of them, flagged, when none were quiet). RTF = the chunks' simulated time over their
  wall time;
* the mean and max density error max(rho/rho0 - 1, 0) averaged over the settled chunks.

Then a pool (water 0.15 m deep in a 0.3 m tank, at rest) at ``--pool`` particles is run
for 2 s and its velocity RMS averaged over the next 0.5 s.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

import hybridfluid as hf
from hybridfluid.bench import QUIET, parse_sizes, timed_chunk
from hybridfluid.scenes import scene_from_dict

CHUNK_SECONDS = 0.25


def bench_dam_break(n: int, surge: float, settle: float, seconds: float) -> dict:
    """The dam break at ``n`` particles: surge and settled rates, settled density error."""
    sim = hf.Simulation(hf.load_scene("dam_break", particles=n))
    sim.step(2)  # compile (or load from the cache) every kernel
    sim.reset()
    t0 = time.perf_counter()
    sim.run(surge)
    wall = time.perf_counter() - t0
    row = {
        "particles": sim.n,
        "surge_rtf": surge / wall,
        "surge_steps_per_s": sim.steps / wall,
    }
    sim.run(settle - surge)
    chunks = []  # (wall, simulated seconds, steps, foreign load, density errors)
    per_step = wall / max(sim.steps, 1)
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end or len(chunks) < 3:
        k = max(1, round(CHUNK_SECONDS / per_step))
        t_sim = sim.time
        w, foreign = timed_chunk(sim, k)
        chunks.append((w, sim.time - t_sim, k, foreign, sim.density_error()))
        per_step = min(per_step, w / k)
    quiet = [c for c in chunks if c[3] < QUIET]
    kept = quiet or chunks
    rtf = statistics.median(c[1] / c[0] for c in kept)
    sps = statistics.median(c[2] / c[0] for c in kept)
    row.update(
        settled_rtf=rtf,
        settled_steps_per_s=sps,
        dt=sim.last_limits.dt,
        chunks=f"{len(kept)}/{len(chunks)}" + ("" if quiet else " (none quiet)"),
        foreign_load=statistics.fmean(c[3] for c in kept),
        err_mean=statistics.fmean(c[4][0] for c in chunks),
        err_max=max(c[4][1] for c in chunks),
        at=sim.time,
    )
    return row


def settled_pool_rms(n: int) -> tuple[int, float]:
    """Velocity RMS of a resting pool after 2 s of settling, over the next 0.5 s."""
    scene = scene_from_dict(
        {
            "name": "pool",
            "particles": n,
            "domain": {"hi": [0.3, 0.3, 0.3]},
            "fluid": [{"shape": "box", "lo": [0, 0, 0], "hi": [0.3, 0.15, 0.3]}],
            "params": {"solver": "pbf", "time_step": 1 / 240},
        }
    )
    sim = hf.Simulation(scene)
    sim.run(2.0)
    rms = []
    for _ in range(5):
        sim.run(0.1)
        v = sim.state.v.astype(np.float64)
        rms.append(float(np.sqrt((v * v).sum(axis=1).mean())))
    return sim.n, statistics.fmean(rms)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=parse_sizes, default=(20_000, 50_000))
    ap.add_argument("--surge", type=float, default=2.0, help="simulated s of the collapse")
    ap.add_argument("--settle", type=float, default=6.0, help="simulated s before timing")
    ap.add_argument("--seconds", type=float, default=3.0, help="timed wall s once settled")
    ap.add_argument("--pool", type=int, default=20_000, help="particles of the pool")
    args = ap.parse_args(argv)
    rows = []
    for n in args.sizes:
        print(f"dam break at {n} particles...", file=sys.stderr, flush=True)
        rows.append(bench_dam_break(n, args.surge, args.settle, args.seconds))
    head = (
        f"{'particles':>9}  {'surge RTF':>9}  {'surge steps/s':>13}  {'settled RTF':>11}  "
        f"{'steps/s':>7}  {'dt ms':>5}  {'chunks':>16}  {'foreign %':>9}  "
        f"{'err mean %':>10}  {'err max %':>9}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        print(
            f"{r['particles']:>9}  {r['surge_rtf']:>9.2f}  {r['surge_steps_per_s']:>13.1f}  "
            f"{r['settled_rtf']:>11.2f}  {r['settled_steps_per_s']:>7.1f}  "
            f"{1e3 * r['dt']:>5.2f}  {r['chunks']:>16}  {100 * r['foreign_load']:>9.0f}  "
            f"{100 * r['err_mean']:>10.2f}  {100 * r['err_max']:>9.1f}"
        )
    print(
        f"(surge: the first {args.surge:g} s from rest; settled: from t = {args.settle:g} s, "
        f"density error over the settled chunks)"
    )
    n, rms = settled_pool_rms(args.pool)
    print(f"settled pool, {n} particles: velocity RMS {1e3 * rms:.1f} mm/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
