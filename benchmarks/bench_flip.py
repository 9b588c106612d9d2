"""FLIP/APIC engine benchmark: particle-steps per second headless, with the share of each
stage, against PBF on the same scene in the same run.

Usage: ``python benchmarks/bench_flip.py [--sizes 50000,100000] [--seconds 10]
[--scene dam_break] [--solvers flip,pbf] [--set key=value ...]``.

For each size and solver the scene (its particle count replaced by the size, ``solver`` set)
is built, stepped once to compile (or load) the kernels, then stepped in calls of 4 substeps
(the viewer's batch) for ``--seconds`` of wall time from t = 0.2 s of the dam break (the
column already falling). Printed per row: substeps/s, particle-steps/s, the mean step (s),
the real-time factor headless (simulated seconds per wall second), and for FLIP the share
of each stage of :class:`hybridfluid.solver.flip.step.Pipeline` (its ``times``) and the
rest of the substep (sorting, the backend's buffers, the speed check). The last column is
the 1-minute load average at the row's end: the machine has 2 cores, so a load above 2
means something else was running. ``NUMBA_CPU_NAME=haswell`` measures AVX2 code.
"""

from __future__ import annotations

import argparse
import os
import time

import hybridfluid as hf
from hybridfluid.params import parse_value


def _row(scene_name: str, solver: str, n: int, seconds: float, sets: dict) -> dict:
    scene = hf.load_scene(scene_name, particles=n, solver=solver, **sets)
    sim = hf.Simulation(scene)
    sim.step(1)  # compile or load the kernels
    sim.advance_to(0.2)
    pipe = getattr(getattr(sim._solver, "stages", None), "pipe", None)
    before = dict(pipe.times) if pipe is not None else {}
    steps0, t0, wall0 = sim.steps, sim.time, time.perf_counter()
    while time.perf_counter() - wall0 < seconds:
        sim.step(4)
    wall = time.perf_counter() - wall0
    steps = sim.steps - steps0
    row = {
        "solver": solver,
        "n": sim.n,
        "steps/s": steps / wall,
        "particle-steps/s": steps * sim.n / wall,
        "dt": (sim.time - t0) / steps,
        "rtf": (sim.time - t0) / wall,
        "load": os.getloadavg()[0],
        "shares": {},
    }
    if pipe is not None:
        spent = {k: v - before.get(k, 0.0) for k, v in pipe.times.items()}
        row["shares"] = {k: v / wall for k, v in spent.items()}
        row["shares"]["rest of the substep"] = 1.0 - sum(row["shares"].values())
        row["solve"] = sim.pressure_solve
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="50000,100000")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--scene", default="dam_break")
    ap.add_argument("--solvers", default="flip,pbf")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    sets = {}
    for item in args.set:
        key, _, value = item.partition("=")
        sets[key] = parse_value(key, value)
    print(
        f"scene {args.scene}, {args.seconds:g} s a row, from t = 0.2 s; "
        f"NUMBA_CPU_NAME={os.environ.get('NUMBA_CPU_NAME', '(host)')}; set {sets or '-'}"
    )
    print(f"{'solver':>6} {'N':>8} {'steps/s':>8} {'p-steps/s':>10} {'dt (s)':>8} {'RTF':>6} load")
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        for solver in args.solvers.split(","):
            r = _row(args.scene, solver, n, args.seconds, sets)
            rows.append(r)
            print(
                f"{r['solver']:>6} {r['n']:>8} {r['steps/s']:>8.2f} {r['particle-steps/s']:>10.3g} "
                f"{r['dt']:>8.4f} {r['rtf']:>6.3f} {r['load']:.2f}",
                flush=True,
            )
            if r["shares"]:
                parts = ", ".join(f"{k} {100 * v:.0f} %" for k, v in r["shares"].items())
                ps = r["solve"]
                print(
                    f"{'':>16}{parts}; pressure solve {ps.last.iterations} iterations (at "
                    f"most {ps.most_iterations}, {ps.unconverged} unconverged)",
                    flush=True,
                )
    by = {(r["solver"], r["n"]): r for r in rows}
    for n in sorted({r["n"] for r in rows}):
        if ("flip", n) in by and ("pbf", n) in by:
            ratio = by[("flip", n)]["rtf"] / by[("pbf", n)]["rtf"]
            print(f"RTF flip / pbf at {n}: {ratio:.2f}")


if __name__ == "__main__":
    main()
