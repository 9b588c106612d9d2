"""The FLIP/APIC particle-to-grid transfer (issue 14, in progress): the parallel gather
against the serial scatter, which give the same bits, at 50k and 200k particles of the dam
break (cells of 2 spacings, ~8 particles each), one velocity component; then the three
components as the substep runs them (:func:`p2g_all`: the scatter in parallel over slabs of
cell layers and components, the same bits again) against three serial scatters.

Usage: ``python benchmarks/bench_flip_transfers.py [--sizes 50000,200000]``. Prints the
best of 5 calls of each, in ms, the numba threads and the load average beside them.
"""

from __future__ import annotations

import argparse
import functools
import time

import numba
import numpy as np

import hybridfluid as hf
from hybridfluid.bench import parse_sizes
from hybridfluid.scenes import resolve
from hybridfluid.solver.flip import mac_grid
from hybridfluid.solver.flip.numba import p2g, p2g_all, p2g_scatter, sort_by_cell


def best_ms(fn, repeats: int = 5) -> float:
    fn()  # compile or load from the cache
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * min(times)


def _three_serial(pos, vel, aff, g, us, ms) -> None:
    for a in range(3):
        p2g_scatter(a, pos, vel[a], aff[a], 1.0, g, us[a], ms[a])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="50000,200000")
    args = ap.parse_args()
    for n in parse_sizes(args.sizes):
        scene = hf.load_scene("dam_break", particles=n)
        r = resolve(scene)
        pos = np.ascontiguousarray(r.positions.T.astype(np.float64))
        g = mac_grid(scene.domain_lo, scene.domain_hi, 2 * r.spacing)
        order = np.zeros(pos.shape[1], np.int64)
        start = np.zeros(g.n_cells + 1, np.int64)
        sort_by_cell(pos, np.arange(pos.shape[1]), g, order, start)
        pos = np.ascontiguousarray(pos[:, order])
        rng = np.random.default_rng(0)
        vel = rng.normal(size=pos.shape[1])
        aff = rng.normal(size=(3, pos.shape[1]))
        u = np.zeros(g.face_shape(0))
        m = np.zeros_like(u)
        gather = best_ms(functools.partial(p2g, 0, pos, vel, aff, 1.0, start, g, u, m))
        scatter = best_ms(functools.partial(p2g_scatter, 0, pos, vel, aff, 1.0, g, u, m))
        vel3 = rng.normal(size=pos.shape)
        aff3 = rng.normal(size=(3, 3, pos.shape[1]))
        us = [np.zeros(g.face_shape(a)) for a in range(3)]
        ms = [np.zeros(g.face_shape(a)) for a in range(3)]
        slabs = best_ms(functools.partial(p2g_all, pos, vel3, aff3, 1.0, g, *us, *ms))

        three = best_ms(functools.partial(_three_serial, pos, vel3, aff3, g, us, ms))
        with open("/proc/loadavg") as f:
            load = f.read().split()[0]
        print(
            f"{pos.shape[1]:>8} particles, one component: gather (parallel) {gather:.1f} ms, "
            f"scatter (serial) {scatter:.1f} ms, ratio {gather / scatter:.1f}; three: "
            f"p2g_all (slabs) {slabs:.1f} ms, serial {three:.1f} ms, ratio "
            f"{three / slabs:.1f} ({numba.get_num_threads()} threads, load {load})"
        )


if __name__ == "__main__":
    main()
