"""Session files: what a live viewer session did to its simulation, recorded so that
``hybridfluid replay`` (:mod:`hybridfluid.replay`) can run it again, headless.

A session file is JSON Lines (UTF-8, one JSON object a line), appended and flushed line by
line while the viewer records, so that a crash leaves a readable prefix. Line 1 is the
header; the scene is the full resolved scene as TOML, ``[derived]`` included::

    {"kind": "header", "format": "hybridfluid-session", "version": 1, "hybridfluid": "0.1.0",
     "created": "2025-05-01T12:00:00+00:00", "backend": "numba", "precision": "f32",
     "particles": 1536, "spacing": 0.0229, "scene": "name = \\"dam_break\\"\\n..."}

Every later line is one thing the viewer's runner did to the simulation, stamped with the
step count ``step`` and the simulated time ``t`` (s) at which it applied it. The runner
applies everything between two batches of substeps, so the stamp is exact: the state after
the batch that ended there::

    batch       {n, end_step, end_t, outcome, digest}   a batch of n substeps (outcome ok,
                                                        blew_up or failed), then a frame;
                                                        digest: CRC-32 of pos, then of vel
    set_params  {params}                                the values now in force
    push        {origin, direction, velocity, radius, depth}
                                                        as Simulation.push received them
                                                        (velocity x pointer_strength)
    control     {action: start|pause|step}              (a step's batch follows it)
    reset       {}
    scene       {scene, particles, spacing, backend, precision}   a scene or count switch
    record      {action: start|stop}

For example::

    {"kind": "batch", "step": 0, "t": 0.0, "n": 4, "end_step": 4,
     "end_t": 0.016666666666666666, "outcome": "ok", "digest": "5d1c1a0e9f0b3c72"}
    {"kind": "record", "step": 4, "t": 0.016666666666666666, "action": "start"}
    {"kind": "push", "step": 4, "t": 0.016666666666666666, "origin": [0.15, 0.79, 0.2],
     "direction": [0.0, -1.0, 0.0], "velocity": [3.0, 0.0, 0.0], "radius": 0.09,
     "depth": null}

A replay starts from the scene's initial state, so the lines before ``record start`` are the
run's history since its last reset or scene load (the runner keeps it, in a temporary file,
so that Record can be pressed at any moment); the frames that matter are those after it.
:func:`read_session` checks every line (JSON, kind, fields, ranges, and that each stamp
follows from the lines before it) and names the line of the first problem.

The package: :mod:`~hybridfluid.session.kinds` (the table of line kinds, their fields and
checks), :mod:`~hybridfluid.session.record` (the recorder), :mod:`~hybridfluid.session.read`
(the reader).
"""

from __future__ import annotations

from .kinds import (
    CONTROL_ACTIONS,
    KINDS,
    LINE_KINDS,
    MAX_LINE_BYTES,
    OUTCOMES,
    RECORD_ACTIONS,
    SESSION_FORMAT,
    SESSION_SUFFIX,
    SESSION_VERSION,
    LineKind,
    SessionError,
    scene_fields,
    state_digest,
)
from .read import Session, SessionRecord, read_session
from .record import HISTORY_LIMIT_BYTES, RecordingError, SessionRecorder

__all__ = [
    "CONTROL_ACTIONS",
    "HISTORY_LIMIT_BYTES",
    "KINDS",
    "LINE_KINDS",
    "MAX_LINE_BYTES",
    "OUTCOMES",
    "RECORD_ACTIONS",
    "SESSION_FORMAT",
    "SESSION_SUFFIX",
    "SESSION_VERSION",
    "LineKind",
    "RecordingError",
    "Session",
    "SessionError",
    "SessionRecord",
    "SessionRecorder",
    "read_session",
    "scene_fields",
    "state_digest",
]
