"""``hybridfluid replay SESSION``: a session recorded live in the viewer, run again headless.

The replay starts from the session's scene at its initial state and calls the
:class:`~hybridfluid.Simulation` API in the sequence the viewer's runner did, line by line
(:mod:`hybridfluid.session` has the format):

* ``batch``: ``sim.step(n)``, the same batching of substeps (the first substep of a call
  starts from the state's own top speed, so ``step(8)`` is not ``step(4); step(4)`` bit for
  bit), then, once recording had started, a frame;
* ``set_params``, ``push``, ``reset``, ``scene``: the same call at the same step count;
  ``control`` lines change nothing by themselves (a step's batch is its own line).

So at the session's own particle count the replay reproduces the live run's frames bit for
bit; it checks each batch's end (step, time, and a CRC of positions and velocities) against
the session and says where it departs, if it does (another machine or library version).

With ``particles=N`` every scene of the session is rebuilt at N particles, and the session
is replayed by simulated time instead: ``advance_to`` each batch's end time (a frame there),
the events applied at the times they were applied live, the pointer pushes along the same
world-space rays with the same radius and forced velocity. Two live parameters are tied to
the particle spacing, and are rescaled by the ratio of the spacings so that they keep their
meaning (:data:`SPACING_POWERS`): ``smoothing_length`` (the neighbour count) and
``particle_mass`` (the rest density). A batch that blew up live is skipped; a live change the
resized simulation refuses is skipped with a warning.

The frames (``--out DIR``) are those after ``record start``: the state then, and the state
after each batch, reset or scene switch, as the page was sent them. The run folder is that of
``hybridfluid run --out``: ``scene.toml`` (the scene at the start of the recording; a later
scene switch adds ``scene_1.toml``, ...), ``frames/`` (:class:`~hybridfluid.io.FrameWriter`),
``vtk/`` unless ``--no-vtk``, and ``manifest.json``.

The package: :mod:`~hybridfluid.replay.engine` (the replay, one method per kind of session
line) and :mod:`~hybridfluid.replay.command` (the command line's :func:`add_arguments` and
:func:`main`).
"""

from __future__ import annotations

from .command import add_arguments, main
from .engine import SPACING_POWERS, FrameInfo, ReplayResult, replay

__all__ = [
    "SPACING_POWERS",
    "FrameInfo",
    "ReplayResult",
    "add_arguments",
    "main",
    "replay",
]
