"""Cold compile time: the kernels every solver and a push need, from an empty Numba cache.

Usage: ``python benchmarks/bench_compile.py`` (it points ``NUMBA_CACHE_DIR`` at a fresh
temporary folder for a child process, so the project's own cache is neither used nor
touched). Prints the seconds to build and step each solver once, as the tests'
``warm_kernels`` fixture does, and the total. Compare two trees in one session, one after
the other, on a quiet machine (``PYTHONPATH=OTHER/src python ...``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile

CHILD = """
import time
t0 = time.perf_counter()
import hybridfluid as hf
for solver in ("pbf", "wcsph", "accurate"):
    t = time.perf_counter()
    sim = hf.Simulation(hf.load_scene("dam_break", particles=500, solver=solver))
    sim.push([0.15, 0.79, 0.2], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0], 0.05)
    sim.step(2)
    print(f"{solver}: {time.perf_counter() - t:.1f} s", flush=True)
print(f"total: {time.perf_counter() - t0:.1f} s")
"""


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="hf-numba-cache-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        with open("/proc/loadavg") as f:
            print(f"load before: {' '.join(f.read().split()[:3])}")
        return subprocess.run([sys.executable, "-c", CHILD], env=env, check=False).returncode


if __name__ == "__main__":
    sys.exit(main())
