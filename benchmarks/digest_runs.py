"""State digests of short runs of every solver, for bit-for-bit comparisons of two trees.

Usage: ``python benchmarks/digest_runs.py`` prints one line per case: the scene, its
overrides, the precision, the step count, the time and a sha256 (16 hex digits) of
positions, velocities, densities and pressures. Each case steps 20 substeps, pushes, steps
10, changes a live parameter and runs 0.01 s, so the push, ``set_params`` and ``run``'s
landing are covered. Run it in two trees (``PYTHONPATH=OTHER/src python ...``) and diff the
output: a refactoring that keeps behaviour gives the same lines.

Compare runs with the same Numba cache state (both cold or both cached): the accurate
solver's f64 density differs by a few ulps between a kernel compiled in the process and
one loaded from the cache (noted in issue 13's closing note).
"""

from __future__ import annotations

import hashlib

import numpy as np

import hybridfluid as hf

CASES = [
    ("dam_break", {"particles": 3000, "solver": "wcsph"}, "f32"),
    ("dam_break", {"particles": 3000, "solver": "wcsph"}, "f64"),
    ("dam_break", {"particles": 3000, "solver": "pbf"}, "f32"),
    ("dam_break", {"particles": 3000, "solver": "pbf"}, "f64"),
    ("dam_break", {"particles": 3000, "solver": "accurate"}, "f32"),
    ("validate_obstacle", {"particles": 1500}, "f64"),
    ("validate_poiseuille", {"particles": 1500}, "f64"),
    ("deck", {"particles": 2000}, "f32"),
]


def digest(sim: hf.Simulation) -> str:
    st = sim.read_state()
    h = hashlib.sha256()
    for a in (st.pos, st.vel, st.rho, st.p):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def main() -> None:
    for name, overrides, precision in CASES:
        sim = hf.Simulation(hf.load_scene(name, **overrides), precision=precision)
        sim.step(20)
        sim.push([0.15, 0.5, 0.1], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], 0.05)
        sim.step(10)
        live = {"xsph_c": 0.05} if sim.params.solver == "pbf" else {"viscosity": 0.02}
        sim.set_params(**live)
        sim.run(0.01)
        print(name, overrides, precision, sim.steps, f"{sim.time:.17g}", digest(sim), flush=True)


if __name__ == "__main__":
    main()
