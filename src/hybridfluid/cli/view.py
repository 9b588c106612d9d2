"""``hybridfluid view``: a scene run live, watched and steered in the browser."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from ..backends import resolve_backend
from ..scenes import load_scene
from ._common import EXIT_OK, UserError, set_command
from .flags import add_backend, add_scene, add_set, parse_overrides


@dataclass(frozen=True)
class ViewOptions:
    """``hybridfluid view``'s command line, checked.

    Attributes:
        scene: the first scene (a built-in name or a scene file).
        port: the port to serve on (0: any free one).
        host: the address to listen on.
        open_browser: open the page in the browser.
        overrides: ``--set`` values, kept when the page loads another scene.
        backend: ``--backend`` (``auto`` or a backend's name).
        record_dir: where the Record button writes sessions.
        fit: fit the particle count to the machine at the start (None: when no
            ``--set particles`` is given).
        new_token: replace this user's kept token (old pages must log in again).
    """

    scene: str
    port: int
    host: str
    open_browser: bool
    overrides: dict[str, Any]
    backend: str
    record_dir: str
    fit: bool | None = None
    new_token: bool = False

    @classmethod
    def from_args(cls, args: argparse.Namespace, argv: Sequence[str]) -> ViewOptions:
        """The options of a parsed command line; :class:`UserError` for a bad one."""
        if not 0 <= args.port <= 65535:
            raise UserError(f"--port {args.port}: expected a port number from 1 to 65535 (0: any)")
        return cls(
            scene=args.scene,
            port=args.port,
            host=args.host,
            open_browser=not args.no_browser,
            overrides=parse_overrides(args.overrides),
            backend=args.backend,
            record_dir=args.record_dir,
            fit=False if args.no_fit else None,
            new_token=args.new_token,
        )


def add_parser(subparsers: Any) -> None:
    """The ``view`` command and its arguments."""
    parser = subparsers.add_parser(
        "view",
        help="watch and steer a scene live in the browser",
        description="Run a scene live and serve the viewer page (HTTP and WebSocket on one\n"
        "port). Prints the URL, with its access token, and opens it in the browser. The\n"
        "simulation runs on as the page watches; several tabs may watch it at once.",
        epilog="Ctrl-C stops the server (exit code 0: stopping is how a viewer ends).\n\n"
        "examples:\n"
        "  hybridfluid view\n"
        "  hybridfluid view drop --set particles=50000 --port 9000\n"
        "  hybridfluid view --no-browser   # open the printed URL yourself",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scene(
        parser,
        default="dam_break",
        help="a built-in scene name or a scene file path (default dam_break)",
    )
    parser.add_argument(
        "--port",
        type=int,
        default=8765,
        metavar="P",
        help="port to serve on (default 8765; when taken, the next free one up to P+20; "
        "0: any free port)",
    )
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        metavar="H",
        help="address to listen on (default 127.0.0.1, this machine only; another one makes "
        "the viewer reachable from the network, still behind its token)",
    )
    parser.add_argument(
        "--no-browser", action="store_true", help="print the URL but do not open a browser"
    )
    add_set(
        parser,
        help="override a scene key or parameter, as for 'run' (kept when the page loads "
        "another scene); repeatable",
    )
    add_backend(
        parser,
        help="compute backend, as for 'run' (default auto: warp on a CUDA GPU, else numba)",
    )
    parser.add_argument(
        "--record-dir",
        default="sessions",
        metavar="DIR",
        help="where the page's Record button writes sessions (default ./sessions); replay "
        "one with 'hybridfluid replay FILE'",
    )
    parser.add_argument(
        "--no-fit",
        action="store_true",
        help="keep the scene's particle count at the start (by default, unless --set "
        "particles=N is given, the viewer measures the real-time factor once the kernels "
        "are ready and, below real time, lowers the count, at most 4x, towards one that "
        "keeps up; the page's 'fit to this machine' goes further)",
    )
    parser.add_argument(
        "--new-token",
        action="store_true",
        help="replace the access token this user's viewers keep across restarts (in "
        "~/.local/state/hybridfluid/viewer-token, readable by you only; an open page "
        "reconnects to a restarted viewer with it); pages logged in before must open the "
        "new URL",
    )
    set_command(parser, main, ViewOptions.from_args)


def main(options: ViewOptions) -> int:
    """``hybridfluid view``: serve the live viewer until Ctrl-C (then exit 0)."""
    overrides = options.overrides
    # Imported here: aiohttp loads only when the viewer runs.
    from ..viewer import server

    # the first scene's solver and precision pick the backend with "auto" (warp on a GPU
    # for f32 and a solver with Warp kernels, as every built-in one has); a bad scene is
    # refused here as the server would refuse it
    solver = load_scene(options.scene, **overrides).params.get("solver")
    try:
        server.serve(
            options.scene,
            host=options.host,
            port=options.port,
            open_browser=options.open_browser,
            overrides=overrides,
            record_dir=options.record_dir,
            fit=options.fit,
            new_token=options.new_token,
            backend=resolve_backend(
                options.backend, precision=overrides.get("precision"), solver=solver
            ),
        )
    except server.ViewerError as exc:  # no free port, an address it cannot bind, ...
        raise UserError(str(exc)) from None
    return EXIT_OK
