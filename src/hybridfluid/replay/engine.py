"""The replay engine: :func:`replay` runs a session's lines again through the Simulation API,
one method per kind of line (:data:`ON_KIND`); what it does is described in
:mod:`hybridfluid.replay`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..params import ParamError
from ..scenes import Scene
from ..session import Session, SessionRecord, read_session, state_digest
from ..simulation import BlowUpError, Simulation

SPACING_POWERS = {"smoothing_length": 1, "particle_mass": 3}
"""Live parameters proportional to a power of the particle spacing (h = 2 s by default; the
mass of a lattice particle is rho0 / sum W, which scales as s^3 at fixed h/s): a replay at
another particle count multiplies a recorded change by (s_new / s_live) ** power."""


@dataclass(frozen=True)
class FrameInfo:
    """Where a replayed frame comes from."""

    index: int
    """The frame's number in the replay's output (0: the state when recording started)."""
    line: int
    """The session line after which it was taken."""
    time: float
    steps: int


@dataclass
class ReplayResult:
    """What a replay did."""

    sim: Simulation
    """The simulation as the replay left it."""
    frames: int = 0
    batches: int = 0
    exact: bool = True
    """Whether every scene ran at its live particle count (the bit-for-bit replay)."""
    verified: bool | None = None
    """Exact replays: whether every batch ended on the live run's step, time and state
    digest (None when not exact)."""
    warnings: list[str] = field(default_factory=list)
    segments: list[dict[str, Any]] = field(default_factory=list)
    """One per scene replayed after recording started: first frame, scene, particles."""


class _Segment:
    """One scene of the session (the header's, or a scene line's) as replayed."""

    def __init__(self, sim: Simulation, *, live_n: int, live_spacing: float, exact: bool):
        self.sim = sim
        self.live_n = live_n
        self.exact = exact
        self.ratio = sim.spacing / live_spacing


def _build(scene: Scene, backend: str, particles: int | None) -> tuple[Simulation, bool]:
    """The session's scene, at ``particles`` when given; whether it is the live one."""
    exact = particles is None or particles == scene.particles
    if not exact:
        scene = scene.with_overrides(particles=particles)
    return Simulation(scene, backend=backend), exact


def replay(
    session: Session | str | Path,
    *,
    particles: int | None = None,
    on_frame: Callable[[Simulation, FrameInfo], None] | None = None,
    on_batch: Callable[[Simulation, int], None] | None = None,
    on_warning: Callable[[str], None] | None = None,
) -> ReplayResult:
    """Replay a session (a :class:`~hybridfluid.session.Session` or a file path).

    ``particles``: rebuild every scene at this many particles (None: as recorded, the
    bit-for-bit replay). ``on_frame(sim, info)`` is called with each frame's state (read
    ``sim.state``; copy what you keep); ``on_batch(sim, batches_done)`` after each batch
    line; ``on_warning(text)`` for each warning (also in :attr:`ReplayResult.warnings`).
    Raises :class:`BlowUpError` (its message names the session line) when the replay blows
    up where the live run did not, SceneError/ParamError when a scene cannot be rebuilt.
    """
    if not isinstance(session, Session):
        session = read_session(session)
    run = _Replay(
        session, particles=particles, on_frame=on_frame, on_batch=on_batch, on_warning=on_warning
    )
    for rec in session.records:
        run.check_stamp(rec)
        ON_KIND[rec.kind](run, rec)
        if run.stopped:
            break
    return run.result


class _Replay:
    """A replay under way: the scene being replayed, what the result says so far, and one
    method per kind of session line (:data:`ON_KIND`)."""

    def __init__(
        self,
        session: Session,
        *,
        particles: int | None,
        on_frame: Callable[[Simulation, FrameInfo], None] | None,
        on_batch: Callable[[Simulation, int], None] | None,
        on_warning: Callable[[str], None] | None,
    ) -> None:
        header = session.header
        self.particles = particles
        self.on_frame, self.on_batch, self.on_warning = on_frame, on_batch, on_warning
        sim, exact = _build(session.scene, header["backend"], particles)
        self.seg = _Segment(
            sim, live_n=header["particles"], live_spacing=header["spacing"], exact=exact
        )
        self.result = ReplayResult(sim=sim, exact=exact, verified=True if exact else None)
        self.recording = False
        """Whether ``record start`` has been replayed (frames are taken from there on)."""
        self.stopped = False
        """Whether ``record stop`` has been replayed (the replay ends there)."""

    def warn(self, text: str) -> None:
        self.result.warnings.append(text)
        if self.on_warning is not None:
            self.on_warning(text)

    def depart(self, rec: SessionRecord, what: str) -> None:
        # first departure only: after it, every later check would fail as well
        if self.result.verified:
            self.result.verified = False
            self.warn(
                f"line {rec.line}: the replay departs from the live run here ({what}); the "
                f"frames from here on are this machine's, not the live run's"
            )

    def frame(self, rec: SessionRecord) -> None:
        if not self.recording:
            return
        sim = self.seg.sim
        info = FrameInfo(self.result.frames, rec.line, sim.time, sim.steps)
        if self.on_frame is not None:
            self.on_frame(sim, info)
        self.result.frames += 1

    def segment_note(self, rec: SessionRecord) -> None:
        if self.recording:
            s = self.seg.sim
            self.result.segments.append(
                {
                    "first_frame": self.result.frames,
                    "line": rec.line,
                    "scene": s.scene.name,
                    "particles": s.n,
                    "live_particles": self.seg.live_n,
                }
            )

    def check_stamp(self, rec: SessionRecord) -> None:
        """An exact replay is where the live run was when it applied the line."""
        s = self.seg.sim
        if self.seg.exact and self.result.verified and (s.steps, s.time) != (rec.step, rec.t):
            self.depart(
                rec,
                f"the live run was at step {rec.step}, t = {rec.t!r} s; the "
                f"replay is at step {s.steps}, t = {s.time!r} s",
            )

    # --- one method per kind of line -------------------------------------------------------

    def batch(self, rec: SessionRecord) -> None:
        """The same call (exact) or the same end time (resized), then a frame."""
        seg, s, f = self.seg, self.seg.sim, rec.fields
        live_ok = f["outcome"] == "ok"
        if not seg.exact:
            if live_ok:  # else the live state did not move; the resized one must not either
                try:
                    s.advance_to(f["end_t"])
                except BlowUpError as exc:
                    raise _at_line(exc, rec) from None
                self.frame(rec)
        else:
            self._exact_batch(rec, live_ok)
        self.result.batches += 1
        if self.on_batch is not None:
            self.on_batch(self.seg.sim, self.result.batches)

    def _exact_batch(self, rec: SessionRecord, live_ok: bool) -> None:
        s, f = self.seg.sim, rec.fields
        try:
            s.step(f["n"])
        except BlowUpError as exc:
            if live_ok:
                raise _at_line(exc, rec) from None
            return  # blew up live as well: the state is left where it was, as it was live
        if not live_ok:
            self.depart(rec, "the live run blew up in this batch; the replay did not")
        elif (s.steps, s.time) != (f["end_step"], f["end_t"]):
            self.depart(
                rec,
                f"the batch ended at step {s.steps}, t = {s.time!r} s, live at step "
                f"{f['end_step']}, t = {f['end_t']!r} s",
            )
        elif state_digest(s.state) != f["digest"]:
            self.depart(rec, "the particles' positions or velocities differ after this batch")
        self.frame(rec)

    def set_params(self, rec: SessionRecord) -> None:
        seg = self.seg
        params = rec.fields["params"]
        if not seg.exact:
            params = {
                k: v * seg.ratio ** SPACING_POWERS[k] if k in SPACING_POWERS else v
                for k, v in params.items()
            }
        try:
            seg.sim.set_params(**params)
        except ParamError as exc:
            self.warn(f"line {rec.line}: set_params skipped: the replay refuses it: {exc}")
            if seg.exact:
                self.depart(rec, "a parameter change the live run accepted was refused")

    def push(self, rec: SessionRecord) -> None:
        f = rec.fields
        self.seg.sim.push(f["origin"], f["direction"], f["velocity"], f["radius"], depth=f["depth"])

    def control(self, rec: SessionRecord) -> None:
        """Start and pause change no state; a step's batch is its own line."""

    def reset(self, rec: SessionRecord) -> None:
        self.seg.sim.reset()
        self.frame(rec)

    def scene(self, rec: SessionRecord) -> None:
        f = rec.fields
        assert rec.scene is not None
        sim, exact = _build(rec.scene, f["backend"], self.particles)
        self.seg = _Segment(sim, live_n=f["particles"], live_spacing=f["spacing"], exact=exact)
        self.result.sim = sim
        if not exact:
            self.result.exact = False
            self.result.verified = None
        self.segment_note(rec)
        self.frame(rec)

    def record(self, rec: SessionRecord) -> None:
        if rec.fields["action"] == "start":
            self.recording = True
            self.segment_note(rec)
            self.frame(rec)
        else:
            self.stopped = True


ON_KIND: dict[str, Callable[[_Replay, SessionRecord], None]] = {
    "batch": _Replay.batch,
    "set_params": _Replay.set_params,
    "push": _Replay.push,
    "control": _Replay.control,
    "reset": _Replay.reset,
    "scene": _Replay.scene,
    "record": _Replay.record,
}
"""What the replay does with each kind of session line after the header
(:data:`hybridfluid.session.LINE_KINDS`, in its order)."""


def _at_line(exc: BlowUpError, rec: SessionRecord) -> BlowUpError:
    return BlowUpError(
        f"session line {rec.line}: {exc}", step=exc.step, time=exc.time, cause=exc.cause
    )
