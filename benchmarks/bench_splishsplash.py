"""SPlisHSPlasH comparison: fluid particle-steps/s of Hybrid Fluid's WCSPH (Numba, CPU) and of
SPlisHSPlasH's WCSPH (C++, OpenMP, its Python bindings ``pysplishsplash``) on the same dam
break, side by side in one run, and their ratio.

Usage: ``python benchmarks/bench_splishsplash.py [--sizes 10k,30k,100k] [--seconds 3]
[--cfl 0.4] [--threads N] [--scene-dir DIR]``.

The peer is not a dependency of Hybrid Fluid: install it with ``pip install pysplishsplash``
(2.19.0 tested). Its wheel bundles a libGLdispatch whose import crashes on some machines;
preloading the system's own works around it. The peer runs in a child process of this script
(one per size: SPlisHSPlasH keeps its simulation in process-wide singletons), and that child
is started with ``LD_PRELOAD`` set to the system's ``libGLdispatch.so.0`` when one is found
and ``LD_PRELOAD`` is not already set; this process does not need it and is not re-executed.

The matched scene, per size (the built-in ``dam_break``: a 1.6 x 0.8 x 0.4 m tank, a water
column 0.3 x 0.6 x 0.4 m in one corner):

* Hybrid Fluid: ``load_scene("dam_break", particles=N, solver="wcsph",
  time_stepping="fixed", time_step=dt)``, everything else at its defaults: Tait EOS with
  c0 = 10 sqrt(2 g H), mu = 2 Pa s, negative pressure clamped, h = 2 spacings.
* SPlisHSPlasH: particleRadius r = spacing / 2, so its support radius 4 r is Hybrid Fluid's
  h; a FluidBlock whose regular lattice (spacing 2 r) has Hybrid Fluid's particle counts per
  axis, starting half a spacing from the walls as Hybrid Fluid's does; WCSPH
  (simulationMethod 0) with stiffness B = rho0 c0^2 / 7 and exponent 7 (the same Tait EOS);
  standard viscosity nu = mu / rho0; no surface tension, vorticity, drag or XSPH; its
  precomputed cubic kernel (its fastest); cflMethod 0 with timeStepSize = dt; z-sort on (its
  default). The tank is a static box of Akinci et al. 2012 boundary particles (regular
  triangle sampling) half a spacing outside Hybrid Fluid's walls, where Hybrid Fluid's
  walls-as-fluid lattice has its first layer, so that the first fluid layer is one spacing
  from the boundary particles (moved out further where the peer's lattice, of one spacing,
  overruns the tank: along z by a quarter spacing at 30k particles). Its default boundary,
  volume maps (Bender et al. 2019), blew this WCSPH up at water stiffness within 100 steps,
  even at a quarter of dt: left out.
* dt = cfl h / (c0 + sqrt(2 g H)), H the column's height: Hybrid Fluid's acoustic limit at
  the column's free-fall speed, the same for both codes.

Timing: both codes are warmed up by the same number of steps (Numba's compile, the peer's
initialisation and boundary sampling and the dam break's first steps are not timed), so they
start the timed rounds at the same simulated time. Each round times ``k`` steps of each code
(the order alternating round by round; ``k`` sized so that the faster code's chunk lasts
about 0.25 s), so both cover the same simulated interval; rounds go on until each code has
been timed for ``--seconds`` (at least 8 rounds, and no more once both together have run for
8 x ``--seconds``). Per chunk, the machine's CPU use by other processes is read from
/proc/stat as ``hybridfluid bench`` does; the median (and the best) of the chunks with under
10 % foreign load is kept, of all chunks when none was that quiet. Only fluid particles count
in particle-steps/s (the peer's boundary particles are part of its cost). After the rounds
both states are checked: finite, inside the tank. Both codes use every core unless
``--threads`` says otherwise (Numba's thread count; OMP_NUM_THREADS for the peer).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# Rounds of timed chunks at the least, and at the most a total timed wall time of both codes
# of MAX_TOTAL x --seconds (the slower code would otherwise run for ratio x --seconds).
MIN_ROUNDS = 8
MAX_TOTAL = 8
# Target wall time of the faster code's chunk, s (the slower code runs the same steps).
CHUNK_SECONDS = 0.25
# The peer's kernel and its gradient: 4, the precomputed cubic spline (its fastest).
PEER_KERNEL = 4
# The bindings' version this script was written against (parameter names may change).
TESTED_PEER = "2.19.0"
INSTALL_HINT = (
    "The peer, SPlisHSPlasH's Python bindings, is installed with\n"
    "    pip install pysplishsplash\n"
    "If importing it then crashes (a segmentation fault inside the libGLdispatch its wheel\n"
    "bundles), preload the system's own copy, e.g.\n"
    "    LD_PRELOAD=/usr/lib/x86_64-linux-gnu/libGLdispatch.so.0 python -c 'import "
    "pysplishsplash'\n"
    "(find it with: ldconfig -p | grep GLdispatch). This script sets that variable for the\n"
    "peer's process by itself when it finds the library."
)


# --- the matched scene ------------------------------------------------------------------


@dataclass(frozen=True)
class Matched:
    """One size's matched dam break, in SI units: what both codes are given."""

    particles: int
    """Fluid particles of Hybrid Fluid's lattice (the peer's lattice has the same counts)."""
    counts: tuple[int, int, int]
    """Lattice points along x, y, z."""
    spacing: float
    """Particle spacing s, m (the peer's particle diameter 2 r)."""
    h: float
    """Hybrid Fluid's smoothing length = the peer's support radius 4 r, m."""
    sound_speed: float
    """c0 of the Tait EOS, m/s."""
    rest_density: float
    viscosity: float
    """Dynamic viscosity mu, Pa s."""
    gravity: tuple[float, float, float]
    dt: float
    """The fixed time step of both codes, s."""
    domain_lo: tuple[float, float, float]
    domain_hi: tuple[float, float, float]

    @property
    def stiffness(self) -> float:
        """B of the Tait EOS p = B ((rho/rho0)^7 - 1): rho0 c0^2 / 7, Pa."""
        return self.rest_density * self.sound_speed**2 / 7.0


def hybrid_scene(n: int, *, cfl: float):
    """Hybrid Fluid's dam break at ``n`` particles with WCSPH at its fixed ``dt`` (from
    :func:`matched_dt`), and that ``dt``."""
    import hybridfluid as hf
    from hybridfluid.scenes import resolve

    scene = hf.load_scene("dam_break", particles=n, solver="wcsph", time_stepping="fixed")
    dt = matched_dt(resolve(scene), cfl=cfl)
    return scene.with_overrides(time_step=dt), dt


def matched_dt(resolved, *, cfl: float) -> float:
    """dt = cfl h / (c0 + sqrt(2 g H)): the acoustic limit at the column's free-fall speed,
    H the height of the fluid's top above the floor."""
    p = resolved.params
    g = math.sqrt(sum(c * c for c in p.gravity))
    top = float(resolved.positions[:, 1].max() + 0.5 * resolved.spacing)
    return cfl * p.smoothing_length / (p.sound_speed + math.sqrt(2.0 * g * top))


def match(sim, dt: float) -> Matched:
    """The matched scene of a Hybrid Fluid simulation that has not stepped yet."""
    import numpy as np

    x0 = np.asarray(sim.state.x, dtype=np.float64)
    # the lattice is a product of one coordinate set per axis: count the distinct values
    counts = tuple(int(np.unique(x0[:, a]).size) for a in range(3))
    if math.prod(counts) != sim.n:
        raise RuntimeError(f"the dam break's lattice is not a box: {counts} for {sim.n}")
    p = sim.params
    lo, hi = sim.domain
    return Matched(
        particles=sim.n,
        counts=counts,
        spacing=float(sim.spacing),
        h=float(p.smoothing_length),
        sound_speed=float(p.sound_speed),
        rest_density=float(p.rest_density),
        viscosity=float(p.viscosity),
        gravity=tuple(float(c) for c in p.gravity),
        dt=float(dt),
        domain_lo=tuple(float(c) for c in lo),
        domain_hi=tuple(float(c) for c in hi),
    )


def peer_lattice(m: Matched) -> tuple[list[float], list[float]]:
    """The first and the last point of the peer's lattice per axis: Hybrid Fluid's counts at
    the uniform spacing s, starting half a spacing from the low walls as Hybrid Fluid's
    lattice does (Hybrid Fluid stretches its spacing per axis to fit the box; the peer has
    one particle radius, so its lattice can overrun a box by a fraction of a spacing)."""
    d = m.spacing
    first = [lo + 0.5 * d for lo in m.domain_lo]
    return first, [f + (c - 1) * d for f, c in zip(first, m.counts, strict=True)]


def peer_tank(m: Matched) -> tuple[list[float], list[float]]:
    """The peer's box (lo, hi): half a spacing outside Hybrid Fluid's walls, where Hybrid
    Fluid's walls-as-fluid lattice has its first layer, so that the boundary particles are
    one spacing from the first fluid layer; moved out further where the peer's lattice
    overruns (along z, where the column spans the tank: 0.25 spacing at 30k particles)."""
    d = m.spacing
    _, last = peer_lattice(m)
    lo = [c - 0.5 * d for c in m.domain_lo]
    hi = [max(c + 0.5 * d, e + d) for c, e in zip(m.domain_hi, last, strict=True)]
    return lo, hi


def peer_scene(m: Matched, *, mesh: str) -> dict[str, Any]:
    """The peer's scene file (its JSON format) for the matched dam break; ``mesh`` is the
    path of a unit cube OBJ (see :func:`write_unit_cube`)."""
    d = m.spacing
    # createFluidBlocks puts its first particle one diameter inside the block's start and
    # places round(extent / diameter) - 1 of them per axis: a block from (first - d) over
    # (count + 1) d gives Hybrid Fluid's counts
    first, _ = peer_lattice(m)
    start = [f - d for f in first]
    end = [s + (c + 1) * d for s, c in zip(start, m.counts, strict=True)]
    lo, hi = peer_tank(m)
    body = {
        "geometryFile": mesh,
        "translation": lo,
        "scale": [b - a for a, b in zip(lo, hi, strict=True)],
        "isDynamic": False,
        "isWall": True,
        "samplingMode": 1,  # regular triangle sampling
    }
    return {
        "Configuration": {
            "pause": False,
            "stopAt": -1.0,
            "particleRadius": 0.5 * d,
            "timeStepSize": m.dt,
            "cflMethod": 0,  # fixed time step
            "simulationMethod": 0,  # WCSPH
            "boundaryHandlingMethod": 0,  # boundary particles (Akinci et al. 2012)
            "kernel": PEER_KERNEL,
            "gradKernel": PEER_KERNEL,
            "gravitation": list(m.gravity),
            "numberOfStepsPerRenderUpdate": 1,
            "enablePartioExport": False,
            "enableVTKExport": False,
            "enableRigidBodyExport": False,
            "enableStateExport": False,
            "WCSPH": {"stiffness": m.stiffness, "exponent": 7.0},
        },
        "Materials": [
            {
                "id": "Fluid",
                "density0": m.rest_density,
                "viscosityMethod": 1,  # standard
                "Standard viscosity": {"viscosity": m.viscosity / m.rest_density},
                "surfaceTensionMethod": 0,
                "vorticityMethod": 0,
                "dragMethod": 0,
                "elasticityMethod": 0,
            }
        ],
        "RigidBodies": [body],
        "FluidBlocks": [{"id": "Fluid", "denseMode": 0, "start": start, "end": end}],
    }


def write_unit_cube(path: Path) -> None:
    """A unit cube [0, 1]^3 as an OBJ, faces wound counter-clockwise seen from outside."""
    corners = [(x, y, z) for z in (0, 1) for y in (0, 1) for x in (0, 1)]  # 1-based below
    # per face: four corners counter-clockwise seen from outside
    quads = [(1, 3, 4, 2), (5, 6, 8, 7), (1, 2, 6, 5), (3, 7, 8, 4), (1, 5, 7, 3), (2, 4, 8, 6)]
    lines = [f"v {x} {y} {z}" for x, y, z in corners]
    for a, b, c, e in quads:
        lines += [f"f {a} {b} {c}", f"f {a} {c} {e}"]
    path.write_text("\n".join(lines) + "\n", encoding="ascii")


# --- the peer's process -------------------------------------------------------------------


def system_gldispatch() -> str | None:
    """Path of the system's libGLdispatch.so.0 (from ``ldconfig -p``, else the usual
    folders), or None."""
    try:
        listing = subprocess.run(
            ["ldconfig", "-p"], capture_output=True, text=True, check=False, timeout=10
        ).stdout
    except (OSError, subprocess.SubprocessError):
        listing = ""
    for line in listing.splitlines():
        if line.strip().startswith("libGLdispatch.so.0 ") and "x86-64" in line:
            path = line.rsplit("=>", 1)[-1].strip()
            if os.path.exists(path):
                return path
    for folder in ("/usr/lib/x86_64-linux-gnu", "/lib/x86_64-linux-gnu", "/usr/lib64"):
        path = os.path.join(folder, "libGLdispatch.so.0")
        if os.path.exists(path):
            return path
    return None


class PeerError(RuntimeError):
    """The peer's process failed; the message says how (and ends with its log's tail)."""


class PeerProcess:
    """SPlisHSPlasH in a child process (this script with ``--peer-worker``), driven by one
    JSON request per line over a pair of pipes; its own output goes to ``log``."""

    def __init__(self, *, log: Path, threads: int | None) -> None:
        env = dict(os.environ)
        self.preload = env.get("LD_PRELOAD") or system_gldispatch()
        if self.preload:
            env["LD_PRELOAD"] = self.preload
        if threads is not None:
            env["OMP_NUM_THREADS"] = str(threads)
        self.log = log
        req_r, req_w = os.pipe()
        rep_r, rep_w = os.pipe()
        with open(log, "wb") as sink:
            self.proc = subprocess.Popen(
                [sys.executable, __file__, "--peer-worker", str(req_r), str(rep_w)],
                pass_fds=(req_r, rep_w),
                stdin=subprocess.DEVNULL,
                stdout=sink,
                stderr=subprocess.STDOUT,
                env=env,
            )
        os.close(req_r)
        os.close(rep_w)
        self._requests = os.fdopen(req_w, "w", encoding="utf-8")
        self._replies = os.fdopen(rep_r, "r", encoding="utf-8")

    def call(self, cmd: str, **args: Any) -> dict[str, Any]:
        """Send one request, return its reply; raises :class:`PeerError`."""
        try:
            self._requests.write(json.dumps({"cmd": cmd, **args}) + "\n")
            self._requests.flush()
            line = self._replies.readline()
        except BrokenPipeError:
            line = ""
        if not line:
            rc = self.proc.wait(timeout=30)
            how = f"killed by signal {-rc}" if rc < 0 else f"exit status {rc}"
            hint = ""
            if rc == -11 and cmd == "init":
                hint = (
                    f"\n(a segmentation fault on import, with LD_PRELOAD={self.preload or ''}:"
                    " see the LD_PRELOAD note in --help)"
                )
            raise PeerError(f"SPlisHSPlasH's process ended ({how}){hint}\n{self.log_tail()}")
        reply = json.loads(line)
        if "error" in reply:
            raise PeerError(f"SPlisHSPlasH: {reply['error']}\n{self.log_tail()}")
        return reply

    def log_tail(self, lines: int = 15) -> str:
        """The last lines of the peer's log."""
        try:
            text = self.log.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(f"  | {t}" for t in text[-lines:])

    def close(self) -> None:
        """Ask the peer to quit and wait for it (killed if it does not)."""
        with contextlib.suppress(PeerError, OSError):
            if self.proc.poll() is None:
                self.call("quit")
        for f in (self._requests, self._replies):
            with contextlib.suppress(OSError):
                f.close()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class _PeerSim:
    """The peer's simulation inside the worker process, with ``step(k)`` for the chunk
    timer."""

    def __init__(self, sph, *, scene_file: str, out_dir: str, kernel: int) -> None:
        self.sph = sph
        base = sph.Exec.SimulatorBase()
        base.init(
            useGui=False,
            sceneFile=scene_file,
            outputDir=out_dir,
            useCache=False,
            initialPause=False,
        )
        base.initSimulation()
        sim = sph.Simulation.getCurrent()
        # the scene file's "kernel" and "gradKernel" do not survive the loading (2.19.0 reads
        # them back as 0, the cubic spline): set them here, before the boundary volumes are
        # computed with them
        sim.setValueInt(sim.KERNEL_METHOD, kernel)
        sim.setValueInt(sim.GRAD_KERNEL_METHOD, kernel)
        # runSimulation() runs the deferred initialisation (the boundary sampling and
        # volumes) and then steps until stopAt: a stopAt just above 0 makes that one step.
        base.setValueFloat(base.STOP_AT, 1e-12)
        base.runSimulation()
        base.setValueFloat(base.STOP_AT, -1.0)  # never stop: timeStepNoGUI steps from now on
        self.base = base
        self.sim = sim
        self.steps = 1

    def step(self, k: int) -> None:
        step = self.base.timeStepNoGUI
        for _ in range(k):
            step()
        self.steps += k

    def settings(self) -> dict[str, Any]:
        """The parameters as the peer holds them (read back, not as written)."""
        sim = self.sim
        ts = sim.getTimeStep()
        fm = sim.getFluidModel(0)
        visc = fm.getViscosityBase()
        out = {
            "simulation_method": sim.getValueInt(sim.SIMULATION_METHOD),
            "time_step_class": type(ts).__name__,
            "boundary_method": sim.getValueInt(sim.BOUNDARY_HANDLING_METHOD),
            "kernel": sim.getValueInt(sim.KERNEL_METHOD),
            "grad_kernel": sim.getValueInt(sim.GRAD_KERNEL_METHOD),
            "cfl_method": sim.getValueInt(sim.CFL_METHOD),
            "z_sort": sim.getValueBool(sim.ENABLE_Z_SORT),
            "particle_radius": sim.getParticleRadius(),
            "support_radius": sim.getSupportRadius(),
            "dt": self.sph.TimeManager.getCurrent().getTimeStepSize(),
            "density0": fm.getDensity0(),
            "viscosity_method": fm.getValueInt(fm.VISCOSITY_METHOD),
            "viscosity": visc.getValueFloat(visc.VISCOSITY_COEFFICIENT) if visc else None,
            "fluid": fm.numActiveParticles(),
            "boundary": sum(
                sim.getBoundaryModel(i).numberOfParticles()
                for i in range(sim.numberOfBoundaryModels())
                if hasattr(sim.getBoundaryModel(i), "numberOfParticles")
            ),
        }
        if type(ts).__name__ == "TimeStepWCSPH":
            out["stiffness"] = ts.getValueFloat(ts.STIFFNESS)
            out["exponent"] = ts.getValueFloat(ts.EXPONENT)
        return out

    def stats(self, lo: list[float], hi: list[float], rest_density: float) -> dict[str, Any]:
        """Simulated time, the fluid's state checks and mean neighbour counts (of the last
        neighbourhood search, made at the start of the last step)."""
        import numpy as np

        sim = self.sim
        fm = sim.getFluidModel(0)
        n = fm.numActiveParticles()
        x = np.asarray(fm.getFieldBuffer("position"))[:n].astype(np.float64)
        v = np.asarray(fm.getFieldBuffer("velocity"))[:n].astype(np.float64)
        rho = np.asarray(fm.getFieldBuffer("density"))[:n].astype(np.float64)
        finite = bool(np.isfinite(x).all() and np.isfinite(v).all())
        tol = 1e-6
        outside = int(
            np.count_nonzero(((x < np.array(lo) - tol) | (x > np.array(hi) + tol)).any(1))
        )
        fluid_nb = sum(sim.numberOfNeighbors(0, 0, i) for i in range(n)) / n
        wall_nb = 0.0
        if sim.numberOfPointSets() > 1:
            wall_nb = sum(sim.numberOfNeighbors(0, 1, i) for i in range(n)) / n
        return {
            "time": self.sph.TimeManager.getCurrent().getTime(),
            "steps": self.steps,
            "finite": finite,
            "outside": outside,
            "top_speed": float(np.sqrt((v * v).sum(1)).max()) if finite else math.nan,
            "compression": float(np.clip(rho / rest_density - 1.0, 0.0, None).mean()),
            "neighbours": fluid_nb,
            "wall_neighbours": wall_nb,
            "threads": len(os.listdir("/proc/self/task")),
            "omp_threads": _omp_max_threads(),
        }


def _omp_max_threads() -> int | None:
    """omp_get_max_threads() of the OpenMP runtime loaded in this process (the peer's
    bundled libgomp), or None."""
    import ctypes

    try:
        with open("/proc/self/maps", encoding="ascii", errors="replace") as fh:
            paths = {ln.split()[-1] for ln in fh if "libgomp" in ln or "libiomp" in ln}
        for path in sorted(paths):
            return int(ctypes.CDLL(path).omp_get_max_threads())
    except (OSError, AttributeError, ValueError):
        pass
    return None


def peer_worker(req_fd: int, rep_fd: int) -> int:
    """The child's loop: one JSON request per line in, one reply per line out."""
    import pysplishsplash as sph  # a crash here ends the process: the parent says so

    from hybridfluid.bench import timed_chunk

    requests = os.fdopen(req_fd, "r", encoding="utf-8")
    replies = os.fdopen(rep_fd, "w", encoding="utf-8")
    peer: _PeerSim | None = None
    for line in requests:
        msg = json.loads(line)
        cmd = msg.pop("cmd")
        try:
            if cmd == "init":
                t0 = time.perf_counter()
                peer = _PeerSim(
                    sph, scene_file=msg["scene"], out_dir=msg["out"], kernel=msg["kernel"]
                )
                reply = {"init_s": time.perf_counter() - t0, **peer.settings()}
            elif cmd == "step":  # untimed steps (the warm-up)
                t0 = time.perf_counter()
                peer.step(msg["k"])
                reply = {"wall": time.perf_counter() - t0}
            elif cmd == "chunk":
                wall, foreign = timed_chunk(peer, msg["k"])
                reply = {"wall": wall, "foreign": foreign}
            elif cmd == "stats":
                reply = peer.stats(msg["lo"], msg["hi"], msg["rest_density"])
            elif cmd == "quit":
                reply = {}
            else:
                reply = {"error": f"unknown request {cmd!r}"}
        except Exception as exc:  # reported to the parent, which stops the benchmark
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        replies.write(json.dumps(reply) + "\n")
        replies.flush()
        if cmd == "quit":
            break
    # the peer's singletons are torn down by the process's exit, not by SimulatorBase.cleanup
    # (which deletes the Simulation under objects the bindings still hold)
    os._exit(0)


# --- one size, both codes -------------------------------------------------------------------


@dataclass(frozen=True)
class CodeRow:
    """One code at one size: particle counts, mean neighbours after the warm-up, the kept
    chunks' median and best ms/step, and their fluid particle-steps/s."""

    code: str
    fluid: int
    boundary: int
    neighbours: float
    wall_neighbours: float
    ms_median: float
    ms_best: float
    chunks: str
    foreign_load: float
    threads: str
    sim_time: float
    top_speed: float
    compression: float
    healthy: bool
    note: str

    @property
    def rate_median(self) -> float:
        return self.fluid * 1e3 / self.ms_median

    @property
    def rate_best(self) -> float:
        return self.fluid * 1e3 / self.ms_best


def _summary(samples: list[tuple[float, float]]) -> tuple[float, float, str, float]:
    """(median, best) ms/step of the quiet chunks (all when none was quiet), the chunks
    kept as 'kept/all', and their mean foreign load."""
    from hybridfluid.bench import QUIET

    quiet = [s for s in samples if s[1] < QUIET]
    kept = quiet or samples
    tag = f"{len(kept)}/{len(samples)}" + ("" if quiet else " (none quiet)")
    return (
        1e3 * statistics.median(s[0] for s in kept),
        1e3 * min(s[0] for s in kept),
        tag,
        statistics.fmean(s[1] for s in kept),
    )


def bench_size(
    n: int, *, seconds: float, cfl: float, folder: Path, threads: int | None, say
) -> tuple[Matched, CodeRow, CodeRow, dict[str, Any]]:
    """Both codes on the matched dam break at ``n`` particles: (the match, Hybrid Fluid's
    row, the peer's row, the peer's settings as read back)."""
    import numba
    import numpy as np

    import hybridfluid as hf
    from hybridfluid.bench import WARMUP_STEPS, timed_chunk

    scene, dt = hybrid_scene(n, cfl=cfl)
    sim = hf.Simulation(scene)
    m = match(sim, dt)
    mesh = folder / "unit_cube.obj"
    if not mesh.exists():
        write_unit_cube(mesh)
    scene_file = folder / f"splishsplash_dam_break_{m.particles}.json"
    scene_file.write_text(json.dumps(peer_scene(m, mesh=str(mesh)), indent=2), encoding="utf-8")

    say(f"{m.particles} particles, dt {1e3 * dt:.4f} ms: Hybrid Fluid compiling, warming up")
    sim.step(2)  # compile (or load from the cache) every kernel
    t0 = time.perf_counter()
    sim.step(WARMUP_STEPS)
    per_h = (time.perf_counter() - t0) / WARMUP_STEPS
    neighbours_h = sim.neighbour_count()

    say(f"{m.particles} particles: SPlisHSPlasH initialising, warming up")
    peer = PeerProcess(log=folder / f"splishsplash_{m.particles}.log", threads=threads)
    try:
        settings = peer.call(
            "init", scene=str(scene_file), out=str(folder / "splishsplash_out"), kernel=PEER_KERNEL
        )
        settings["preload"] = peer.preload
        peer.call("step", k=1)  # the same 2 + WARMUP_STEPS steps as Hybrid Fluid
        per_p = peer.call("step", k=WARMUP_STEPS)["wall"] / WARMUP_STEPS
        lo, hi = peer_tank(m)
        probe = dict(lo=lo, hi=hi, rest_density=m.rest_density)
        before = peer.call("stats", **probe)
        if abs(before["time"] - sim.time) > 0.5 * dt:
            raise RuntimeError(f"out of step: peer t = {before['time']}, Hybrid t = {sim.time}")

        samples_h: list[tuple[float, float]] = []
        samples_p: list[tuple[float, float]] = []
        timed_h = timed_p = 0.0
        rounds = 0
        ks = []
        while rounds < MIN_ROUNDS or min(timed_h, timed_p) < seconds:
            # the same k steps for both codes in every round (the same simulated interval),
            # sized from the fastest step seen so far: a loaded warm-up must not shrink the
            # chunks below what /proc/stat's 10 ms ticks can resolve
            k = max(1, round(CHUNK_SECONDS / min(per_h, per_p)))
            ks.append(k)
            for code in ("hybrid", "peer") if rounds % 2 == 0 else ("peer", "hybrid"):
                if code == "hybrid":
                    wall, foreign = timed_chunk(sim, k)
                    samples_h.append((wall / k, foreign))
                    timed_h += wall
                    per_h = min(per_h, wall / k)
                else:
                    r = peer.call("chunk", k=k)
                    samples_p.append((r["wall"] / k, r["foreign"]))
                    timed_p += r["wall"]
                    per_p = min(per_p, r["wall"] / k)
            rounds += 1
            if rounds >= MIN_ROUNDS and (timed_h + timed_p) > MAX_TOTAL * seconds:
                break
        after = peer.call("stats", **probe)
    finally:
        peer.close()
    say(f"{m.particles} particles: {rounds} rounds of {min(ks)}-{max(ks)} steps of each code")

    x = np.asarray(sim.state.x, dtype=np.float64)
    v = np.asarray(sim.state.v, dtype=np.float64)
    d_lo, d_hi = np.array(m.domain_lo), np.array(m.domain_hi)
    finite_h = bool(np.isfinite(x).all() and np.isfinite(v).all())
    outside_h = int(np.count_nonzero(((x < d_lo) | (x > d_hi)).any(1)))
    med, best, tag, load = _summary(samples_h)
    row_h = CodeRow(
        code="Hybrid Fluid",
        fluid=sim.n,
        boundary=0,
        neighbours=neighbours_h,
        wall_neighbours=0.0,
        ms_median=med,
        ms_best=best,
        chunks=tag,
        foreign_load=load,
        threads=f"{numba.get_num_threads()} Numba ({numba.threading_layer()})",
        sim_time=sim.time,
        top_speed=float(np.sqrt((v * v).sum(1)).max()),
        compression=sim.density_error()[0],
        healthy=finite_h and outside_h == 0,
        note="" if finite_h and outside_h == 0 else f"{outside_h} outside, finite {finite_h}",
    )
    med, best, tag, load = _summary(samples_p)
    healthy_p = after["finite"] and after["outside"] == 0
    row_p = CodeRow(
        code="SPlisHSPlasH",
        fluid=settings["fluid"],
        boundary=settings["boundary"],
        neighbours=before["neighbours"],
        wall_neighbours=before["wall_neighbours"],
        ms_median=med,
        ms_best=best,
        chunks=tag,
        foreign_load=load,
        threads=f"{after['omp_threads']} OpenMP ({after['threads']} in process)",
        sim_time=after["time"],
        top_speed=after["top_speed"],
        compression=after["compression"],
        healthy=healthy_p,
        note="" if healthy_p else f"{after['outside']} outside, finite {after['finite']}",
    )
    return m, row_h, row_p, settings


# --- output -----------------------------------------------------------------------------


def _rate(value: float) -> str:
    """A rate with an SI prefix: 5.12e6 -> '5.12 M'."""
    for scale, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(value) >= scale:
            return f"{value / scale:.2f} {prefix}"
    return f"{value:.2f} "


def format_table(results: list[tuple[Matched, CodeRow, CodeRow, dict[str, Any]]]) -> str:
    """Both codes' rows per size, then the ratio."""
    head = (
        "size",
        "code",
        "fluid",
        "boundary",
        "neighbours",
        "dt ms",
        "ms/step",
        "fluid p-steps/s",
        "best",
        "chunks",
        "foreign %",
        "t end s",
        "v max",
        "compr %",
        "ok",
    )
    body: list[tuple[str, ...]] = []
    for m, row_h, row_p, _ in results:
        for r in (row_h, row_p):
            nb = f"{r.neighbours:.1f}"
            if r.wall_neighbours:
                nb += f" +{r.wall_neighbours:.1f}w"
            body.append(
                (
                    f"{m.particles}",
                    r.code,
                    f"{r.fluid}",
                    f"{r.boundary}",
                    nb,
                    f"{1e3 * m.dt:.4f}",
                    f"{r.ms_median:.2f}",
                    _rate(r.rate_median),
                    _rate(r.rate_best),
                    r.chunks,
                    f"{100 * r.foreign_load:.0f}",
                    f"{r.sim_time:.3f}",
                    f"{r.top_speed:.2f}",
                    f"{100 * r.compression:.2f}",
                    "yes" if r.healthy else f"NO: {r.note}",
                )
            )
        ratio_med = row_h.rate_median / row_p.rate_median
        ratio_best = row_h.rate_best / row_p.rate_best
        body.append(
            ("", "ratio H/S", "", "", "", "", "", f"{ratio_med:.2f}x", f"{ratio_best:.2f}x")
            + ("",) * 6
        )
    widths = [max([len(head[i])] + [len(b[i]) for b in body]) for i in range(len(head))]
    lines = ["  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the comparison and print its table."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--peer-worker"]:
        return peer_worker(int(argv[1]), int(argv[2]))
    from hybridfluid.bench import parse_sizes  # not in the peer's process: no Numba there

    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0].replace("\n", " "),
        epilog=INSTALL_HINT,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "--sizes", type=parse_sizes, default=(10_000, 30_000, 100_000), help="default 10k,30k,100k"
    )
    ap.add_argument(
        "--seconds",
        type=float,
        default=3.0,
        help="timed wall s per size of each code (default 3); at least 8 rounds, at most "
        "8x this of both codes together",
    )
    ap.add_argument(
        "--cfl", type=float, default=0.4, help="dt = CFL h / (c0 + sqrt(2 g H)) (default 0.4)"
    )
    ap.add_argument(
        "--threads", type=int, default=None, help="threads of both codes (default: all cores)"
    )
    ap.add_argument(
        "--scene-dir", type=Path, default=None, help="keep the peer's scenes and logs here"
    )
    args = ap.parse_args(argv)

    if importlib.util.find_spec("pysplishsplash") is None:
        print(
            f"error: pysplishsplash is not installed in this environment ({sys.executable}).\n"
            f"{INSTALL_HINT}",
            file=sys.stderr,
        )
        return 2
    from importlib.metadata import version

    peer_version = version("pysplishsplash")
    import numba

    import hybridfluid as hf

    if args.threads is not None:
        numba.set_num_threads(args.threads)

    def say(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory(prefix="bench_splishsplash_") as tmp:
        folder = args.scene_dir or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        results = []
        try:
            for n in args.sizes:
                results.append(
                    bench_size(
                        n,
                        seconds=args.seconds,
                        cfl=args.cfl,
                        folder=folder,
                        threads=args.threads,
                        say=say,
                    )
                )
        except PeerError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1

    print(format_table(results))
    s = results[-1][3]
    cores = len(os.sched_getaffinity(0))
    print(
        f"\nHybrid Fluid {hf.__version__} (f32, {results[-1][1].threads}) against "
        f"pysplishsplash {peer_version} (tested {TESTED_PEER}; {results[-1][2].threads}), "
        f"{cores} cores; LD_PRELOAD of the peer: {s['preload'] or 'none'}."
    )
    print(
        f"Peer as read back: method {s['simulation_method']} ({s['time_step_class']}), "
        f"boundary method {s['boundary_method']}, kernel {s['kernel']}/{s['grad_kernel']}, "
        f"cfl method {s['cfl_method']}, z-sort {s['z_sort']}, stiffness {s.get('stiffness'):.5g} "
        f"Pa, exponent {s.get('exponent'):g}, viscosity method {s['viscosity_method']} "
        f"nu {s['viscosity']:.3g} m^2/s, rho0 {s['density0']:g}."
    )
    for m, _, _, st in results:
        print(
            f"  {m.particles}: counts {m.counts}, spacing {1e3 * m.spacing:.3f} mm, "
            f"h = 4 r {1e3 * m.h:.3f} mm (peer r {1e3 * st['particle_radius']:.3f}, support "
            f"{1e3 * st['support_radius']:.3f}), c0 {m.sound_speed:.2f} m/s, peer init "
            f"{st['init_s']:.2f} s"
        )
    print(
        "neighbours: fluid neighbours per fluid particle after the warm-up (+w: the peer's "
        "boundary particles besides); compr: mean max(rho/rho0 - 1, 0) at the end (each code "
        "its own density estimate); ok: finite and inside the tank at the end."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
