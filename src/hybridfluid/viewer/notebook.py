"""The live viewer inline in a notebook (Jupyter, VS Code): ``hybridfluid.viewer.show(sim)``.

The notebook keeps driving the simulation (``sim.step()``, ``sim.advance_to()``,
``sim.run()`` in its cells) while the view follows it. :func:`show` starts the viewer's
server (:class:`~hybridfluid.viewer.server.ViewerServer`, the same page, token and checks as
``hybridfluid view``) in a thread of its own on a free loopback port, around a
:class:`NotebookRunner`, and displays the page in an ``<iframe>`` in the cell's output.

- **Following.** The runner never steps. It follows the simulation
  (:meth:`Simulation.follow <hybridfluid.Simulation.follow>`): every call that steps is taken
  in batches of at most 1/30 s of wall time (the same bits), and after each batch the
  notebook's thread publishes a frame, at most :data:`MAX_FPS` a second, so that a long
  ``advance_to`` is watched as it runs.
- **What the page may change.** The live parameters (the panel's sliders) and pointer pushes
  are applied by the runner's thread under the simulation's lock, between two of the
  notebook's batches: the notebook sees them at its next step. The page's run controls
  (Start, Pause, Step, Reset), scene loads, "fit to this machine" and recording are refused
  with an error that says why: the notebook drives this simulation.
- **Security.** As ``hybridfluid view``: loopback only, a random token, the WebSocket only
  from the page's own origin. Two differences make the page work inside the notebook's page
  (another origin): the token is in the page's path (``/TOKEN/``, its files under
  ``/TOKEN/static/``) instead of a SameSite=Strict cookie, which a browser does not send to
  a frame of another site; and the page may be framed by loopback origins and VS Code's
  webviews only (``Content-Security-Policy: frame-ancestors``) instead of by none.
"""

from __future__ import annotations

import concurrent.futures
import html
import json
import threading
import time as _time
from pathlib import Path
from typing import Any

from aiohttp import web

from ..simulation import Simulation
from . import protocol
from .runner import DEFAULT_RECORD_DIR, RunnerStoppedError, SimRunner
from .server import STATIC_DIR, ServerThread, ViewerServer, _forbidden, _same

__all__ = ["FRAME_ANCESTORS", "NotebookRunner", "NotebookServer", "NotebookView", "show"]

MAX_FPS = 30.0
"""The most frames a second the notebook's thread encodes while it steps."""

DRIVEN_S = 1.0
"""The page shows the simulation as running while the notebook stepped it this recently (s)."""

FRAME_ANCESTORS = (
    "'self' http://localhost:* http://127.0.0.1:* "
    "https://localhost:* https://127.0.0.1:* vscode-webview: vscode-file:"
)
"""Who may frame the notebook's page: notebook servers on this machine and VS Code."""

DRIVES = (
    "the notebook drives this simulation: step it there (sim.step(), sim.advance_to(t), "
    "sim.run(seconds)); the page changes only the live parameters and pushes"
)


def _refused(what: str) -> concurrent.futures.Future:
    fut: concurrent.futures.Future = concurrent.futures.Future()
    fut.set_exception(ValueError(f"{what} is not available in a notebook view: {DRIVES}"))
    return fut


class NotebookRunner(SimRunner):
    """A :class:`SimRunner` around a simulation that another thread steps (the notebook's):
    it follows the simulation instead of stepping it (the module docstring)."""

    def __init__(self, sim: Simulation, *, record_dir: str | Path = DEFAULT_RECORD_DIR) -> None:
        super().__init__(sim, record_dir=record_dir)
        self._followed = (sim.steps, sim.time)
        self._published_at = -1.0
        self._driven_at: float | None = None
        self._follow_lock = threading.Lock()
        self._params_seen = sim.params
        self._stale = False  # a batch's frame was skipped (the rate): the thread publishes it
        self._unfollow = sim.follow(self._on_batch)

    # --- following (the notebook's thread) ---------------------------------------------------

    def _on_batch(self, sim: Simulation) -> None:
        """After each of the notebook's batches (and after a reset or restore): count it and
        publish a frame, at most :data:`MAX_FPS` a second (always after a jump back)."""
        now = _time.perf_counter()
        with self._follow_lock:
            steps, time = sim.steps, sim.time
            last_steps, last_time = self._followed
            self._followed = (steps, time)
            back = steps < last_steps or time < last_time
            params_changed = sim.params is not self._params_seen
            self._params_seen = sim.params
            if back:
                # a reset or a restore: another state, and maybe other parameters
                self._restart_rates()
                self._info = self._describe()
                self._emit_scene()
            elif params_changed:
                # the notebook changed parameters (sim.set_params in a cell): the panel follows
                self._info = self._describe()
                self._emit(protocol.event("params", params=sim.params.to_dict(), changed=[]))
            if not back:
                with self._stats_lock:
                    self._total_steps += steps - last_steps
                    self._total_sim_seconds += time - last_time
                self._driven_at = now
                self._running = True
            if back or now - self._published_at >= 1.0 / MAX_FPS:
                self._published_at = now
                self._set_stale(False)
                self._publish()
            else:
                # too soon after the last frame: the runner's thread publishes this state
                # once the interval is up, unless a newer batch does first (so the state a
                # cell ends on is always shown)
                self._set_stale(True)

    def _set_stale(self, stale: bool) -> None:
        with self._cond:
            self._stale = stale
            if stale:
                self._cond.notify_all()

    def _publish_stale(self) -> None:
        """The runner's thread: publish the state whose frame the rate skipped."""
        with self._follow_lock:  # the notebook's thread's order: this lock, then the sim's
            with self._cond:
                if not self._stale:
                    return
                self._stale = False
            self._published_at = _time.perf_counter()
            self._publish()

    def _emit_scene(self) -> None:
        self._emit(protocol.event("scene", **self.describe()))

    def _publish(self) -> bool:
        # under the simulation's lock: the runner's thread publishes too (its first frame),
        # and must not read the state while the notebook's batch writes it
        with self.sim._lock:
            return super()._publish()

    def stats(self) -> dict[str, Any]:
        """:meth:`SimRunner.stats`, running while the notebook stepped within :data:`DRIVEN_S`."""
        driven = self._driven_at
        self._running = driven is not None and _time.perf_counter() - driven < DRIVEN_S
        return super().stats()

    # --- the page's commands ----------------------------------------------------------------

    def start(self) -> concurrent.futures.Future:
        # the server starts its runner when it starts: here that only starts the thread that
        # applies the page's parameter changes and pushes (and publishes the first frame)
        with self._cond:
            started = self._thread is not None
        if started:
            return _refused("Start")
        return self._submit(lambda: None)

    def pause(self) -> concurrent.futures.Future:
        return _refused("Pause")

    def step_once(self) -> concurrent.futures.Future:
        return _refused("Step")

    def reset(self) -> concurrent.futures.Future:
        return _refused("Reset (call sim.reset() in the notebook)")

    def load_scene(self, *args: Any, **kwargs: Any) -> concurrent.futures.Future:
        return _refused("Loading a scene")

    def fit(self, *args: Any, **kwargs: Any) -> concurrent.futures.Future:
        return _refused("Fitting the particle count")

    def start_recording(self) -> concurrent.futures.Future:
        return _refused("Recording")

    # --- the runner's thread: commands only, never a step ------------------------------------

    def _main(self) -> None:
        try:
            self._publish()
            while True:
                stale = False
                with self._cond:
                    while not (self._stopping or self._commands):
                        if not self._stale:
                            self._cond.wait()
                            continue
                        wait = self._published_at + 1.0 / MAX_FPS - _time.perf_counter()
                        if wait <= 0:
                            stale = True
                            break
                        self._cond.wait(wait)
                    if self._stopping:
                        break
                    commands = list(self._commands)
                    self._commands.clear()
                    self._queued_pushes.clear()
                    self._interrupt = False
                if stale:
                    self._publish_stale()
                # each command takes the simulation's lock: it waits for the notebook's
                # batch in progress to end, and acts before the next
                self._apply_commands(commands)
        finally:
            with self._cond:
                self._stopping = True
                left = list(self._commands)
                self._commands.clear()
                self._queued_pushes.clear()
            stopped = RunnerStoppedError("the simulation runner has stopped")
            for _, fut in left:
                if fut.set_running_or_notify_cancel():
                    fut.set_exception(stopped)

    def stop(self, *, timeout: float | None = 30.0) -> bool:
        self._unfollow()
        return super().stop(timeout=timeout)


class NotebookServer(ViewerServer):
    """The viewer's server for a page inside a notebook's page: the token in the page's path
    and framing by loopback origins (the module docstring). ``url``: the page's address."""

    @property
    def url(self) -> str:
        # the token in the query too: the page's WebSocket URL takes it from there
        return f"{self.origin}/{self.token}/?token={self.token}"

    def _welcome(self) -> str:
        # the page hides what the notebook drives (its run controls, scene, count, fit)
        event = json.loads(super()._welcome())
        event["driver"] = "notebook"
        return json.dumps(event)

    def _make_app(self) -> web.Application:
        app = super()._make_app()
        app.router.add_get("/{tok}/", self._index)
        app.router.add_get("/{tok}/static/{path:.*}", self._static)
        return app

    @web.middleware
    async def _security(self, request: web.Request, handler: Any) -> web.StreamResponse:
        tok = request.match_info.get("tok")
        if tok is not None:
            if not self._allowed_host(request):
                return _forbidden(f"unexpected Host header {request.host!r}")
            if not _same(tok, self.token):
                return _forbidden("wrong token")
            return await handler(request)
        return await ViewerServer._security(self, request, handler)

    async def _index(self, request: web.Request) -> web.StreamResponse:
        path = self._file("index.html")
        if path is None:
            raise web.HTTPNotFound(text="404: the viewer page is not installed\n")
        # the page's files relative to its path (/TOKEN/), where the token lets them through
        text = path.read_text(encoding="utf-8")
        text = text.replace('href="/static/', 'href="static/').replace(
            'src="/static/', 'src="static/'
        )
        return web.Response(text=text, content_type="text/html")

    @staticmethod
    async def _headers(request: web.Request, response: web.StreamResponse) -> None:
        await ViewerServer._headers(request, response)
        response.headers.pop("X-Frame-Options", None)
        response.headers["Content-Security-Policy"] = f"frame-ancestors {FRAME_ANCESTORS}"


class NotebookView:
    """The handle :func:`show` returns: ``url`` (the page, with its token), ``close()``."""

    def __init__(self, thread: ServerThread, runner: NotebookRunner) -> None:
        self._thread = thread
        self.runner = runner
        self.url: str = thread.server.url
        self.closed = False

    def iframe_html(self, width: str | int = "100%", height: int = 520) -> str:
        """The ``<iframe>`` that shows the page (what :func:`show` displays)."""
        w = f"{width}px" if isinstance(width, int) else width
        return (
            f'<iframe src="{html.escape(self.url)}" style="width: {html.escape(w)}; '
            f'height: {int(height)}px; border: 0" allow="fullscreen" '
            f'title="hybridfluid live view"></iframe>'
        )

    def close(self) -> None:
        """Stop following and serving (the simulation stays as it is)."""
        if not self.closed:
            self.closed = True
            self._thread.stop()

    def __repr__(self) -> str:
        state = "closed" if self.closed else self.url
        return f"<hybridfluid notebook view: {state}>"


def show(
    sim: Simulation,
    *,
    width: str | int = "100%",
    height: int = 520,
    port: int = 0,
    display: bool = True,
    static_dir: Path | str = STATIC_DIR,
) -> NotebookView:
    """Show the live viewer of ``sim`` in the notebook's output, following it as the
    notebook steps it (the module docstring). ``port``: 0 for any free one. ``display``:
    display the frame (IPython's ``display``; False: only return the handle, whose ``url``
    any browser on this machine may open). Returns a :class:`NotebookView`; ``close()`` it
    to stop the server (a second ``show`` of the same simulation is a second view)."""
    runner = NotebookRunner(sim)
    server = NotebookServer(runner, static_dir=static_dir)
    try:
        thread = ServerThread(server).start(port)
    except BaseException:
        runner.stop(timeout=0)
        raise
    view = NotebookView(thread, runner)
    if display:
        from IPython.display import IFrame
        from IPython.display import display as ipython_display

        ipython_display(IFrame(view.url, width=width, height=height))
    return view
