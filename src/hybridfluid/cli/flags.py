"""The flags several commands share, each declared once (its help, where it differs by
command, passed in), and the reader of ``--set KEY=VALUE``."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from typing import Any

from ..params import PARAM_SPECS, ParamError, parse_value, unknown_key_message
from ..scenes import SCENE_SPECS
from ._common import UserError

PRECISIONS = ("f32", "f64")


def add_scene(parser: argparse.ArgumentParser, *, help: str, default: str | None = None) -> None:
    """The optional ``SCENE`` positional: a built-in scene name or a scene file."""
    parser.add_argument("scene", metavar="SCENE", nargs="?", default=default, help=help)


def add_set(parser: argparse.ArgumentParser, *, help: str) -> None:
    """``--set KEY=VALUE``, repeatable, into ``overrides`` (read by :func:`parse_overrides`)."""
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides", help=help
    )


def add_out(parser: argparse.ArgumentParser, *, help: str, default: str | None = None) -> None:
    """``--out DIR``: the folder a command writes into."""
    parser.add_argument("--out", default=default, metavar="DIR", help=help)


def add_backend(parser: argparse.ArgumentParser, *, help: str) -> None:
    """``--backend``: auto or a compute backend by name."""
    from ..backends import BACKENDS  # light: the backends themselves are imported lazily

    parser.add_argument("--backend", choices=("auto", *BACKENDS), default="auto", help=help)


def add_precision(
    parser: argparse.ArgumentParser, *, help: str, default: str | None = None
) -> None:
    """``--precision f32|f64``."""
    parser.add_argument("--precision", choices=PRECISIONS, default=default, help=help)


def add_fields(parser: argparse.ArgumentParser, *, help: str) -> None:
    """``--fields LIST``: the per-particle fields an export writes."""
    parser.add_argument("--fields", metavar="LIST", help=help)


def add_quiet(parser: argparse.ArgumentParser, *, help: str) -> None:
    """``--quiet``/``-q``."""
    parser.add_argument("--quiet", "-q", action="store_true", help=help)


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` items as typed, validated values (the last one of a key wins).

    Scene keys (``particles``, ``seed``) are whole numbers (``1e5`` is accepted); parameters
    are parsed by :func:`hybridfluid.params.parse_value`. Raises :class:`UserError`.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UserError(
                f"--set {item!r}: expected KEY=VALUE, e.g. --set particles=50000 or "
                f"--set viscosity=0.2"
            )
        if key in SCENE_SPECS:
            out[key] = _parse_scene_key(key, text)
        elif key in PARAM_SPECS:
            try:
                out[key] = parse_value(key, text)
            except ParamError as exc:
                raise UserError(f"--set {exc}") from None
        else:
            known = [*SCENE_SPECS, *PARAM_SPECS]
            raise UserError("--set: " + unknown_key_message(key, known, "scene key or parameter"))
    return out


def _parse_scene_key(key: str, text: str) -> int:
    """A whole-number scene key, range-checked against its spec."""
    spec = SCENE_SPECS[key]
    try:
        number = float(text)
    except ValueError:
        number = math.nan
    if not (math.isfinite(number) and number.is_integer()):
        shown = text.strip() if len(text.strip()) <= 40 else text.strip()[:37] + "..."
        raise UserError(f"--set {key} = {shown!r}: expected a whole number, {spec.range_text()}")
    value = int(number)
    if not spec.low <= value <= spec.high:
        raise UserError(f"--set {key} = {value} is out of range: {spec.range_text()}")
    return value
