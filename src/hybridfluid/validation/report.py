"""The validation report: ``report.md`` and ``report.html`` (the same content), ``results.json``
(machine-readable), and per case a folder with its PNG plots and CSV series.

Both documents are rendered from one list of blocks (:func:`_document`), so they cannot
drift apart. matplotlib (Agg backend) is imported only when a plot is drawn.
"""

from __future__ import annotations

import html
import json
import math
import platform
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from .model import CaseResult, Panel, Plot

__all__ = ["write_case_files", "write_report", "write_summary"]

REPORT_MD = "report.md"
REPORT_HTML = "report.html"
RESULTS_JSON = "results.json"


# --- per-case files ----------------------------------------------------------------------


def write_case_files(result: CaseResult, out_dir: Path) -> None:
    """The case's PNG plots and CSV tables into ``out_dir/NAME/`` (overwritten)."""
    folder = Path(out_dir) / result.name
    folder.mkdir(parents=True, exist_ok=True)
    for name, columns in result.tables.items():
        _write_csv(folder / f"{name}.csv", columns, result)
    for plot in result.plots:
        _draw(plot, folder / f"{plot.name}.png")


def _write_csv(path: Path, columns: dict[str, np.ndarray], result: CaseResult) -> None:
    names = list(columns)
    arrays = [np.asarray(columns[c], dtype=np.float64) for c in names]
    n = max((len(a) for a in arrays), default=0)
    data = np.full((n, len(names)), np.nan)
    for k, a in enumerate(arrays):
        data[: len(a), k] = a
    head = (
        f"# hybridfluid validate {result.name}, resolution R = {result.resolution}"
        f"{' (quick)' if result.quick else ''}: simulated series\n" + ",".join(names) + "\n"
    )
    with open(path, "w", encoding="utf-8") as f:
        f.write(head)
        np.savetxt(f, data, delimiter=",", fmt="%.8g")


def _draw(plot: Plot, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    n = len(plot.panels)
    cols = min(n, plot.columns or n)
    rows = -(-n // cols)
    w, h = plot.panel_size
    fig, axes = plt.subplots(rows, cols, figsize=(w * cols, h * rows), squeeze=False)
    try:
        for k, ax in enumerate(axes.flat):
            if k < n:
                _draw_panel(ax, plot.panels[k], Circle, Rectangle)
            else:
                ax.set_visible(False)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)


def _draw_panel(ax: Any, panel: Panel, circle: Any, rectangle: Any) -> None:
    for s in panel.series:
        x, y = np.asarray(s.x, dtype=float), np.asarray(s.y, dtype=float)
        if panel.logy:  # a log axis cannot show 0 (the state at rest at t = 0)
            keep = y > 0
            x, y = x[keep], y[keep]
        kw: dict[str, Any] = {"label": s.label or None}
        if s.color is not None:
            kw["color"] = s.color
        if s.style == "points":
            ax.scatter(x, y, s=2.0, linewidths=0, alpha=0.6, zorder=3, **kw)
        elif s.style == "markers":
            ax.plot(x, y, "o", markersize=4, markerfacecolor="none", **kw)
        elif s.style == "crosses":
            ax.plot(x, y, "x", markersize=5, **kw)
        elif s.style == "dashed":
            ax.plot(x, y, "--", **kw)
        else:
            ax.plot(x, y, "-", **kw)
    for shape in panel.shapes:
        if shape.kind == "rect":
            w, h = shape.hi[0] - shape.lo[0], shape.hi[1] - shape.lo[1]
            ax.add_patch(rectangle(shape.lo, w, h, fill=False, edgecolor="k", linewidth=1.0))
        else:
            ax.add_patch(circle(shape.lo, shape.radius, fill=False, edgecolor="k", linewidth=1.0))
    for y, label in panel.hlines:
        ax.axhline(y, color="C3", linestyle=":", linewidth=1.0, label=label)
    if panel.logy:
        ax.set_yscale("log")
    if panel.xlim is not None:
        ax.set_xlim(*panel.xlim)
    if panel.ylim is not None:
        ax.set_ylim(*panel.ylim)
    if panel.equal_aspect:
        ax.set_aspect("equal")
    ax.set_title(panel.title)
    ax.set_xlabel(panel.xlabel)
    ax.set_ylabel(panel.ylabel)
    ax.grid(True, alpha=0.3)
    if any(s.label for s in panel.series) or panel.hlines:
        ax.legend(
            fontsize=7, markerscale=3 if any(s.style == "points" for s in panel.series) else 1
        )


# --- the documents -----------------------------------------------------------------------

# A block: ("h", level, text) | ("p", text) | ("table", header, rows) | ("img", src, alt)
# | ("ul", items) | ("links", [(text, href)])
Block = tuple


def _document(results: Sequence[CaseResult], meta: dict[str, Any]) -> list[Block]:
    R = meta["resolution"]
    quick = meta["quick"]
    doc: list[Block] = [("h", 1, "Hybrid Fluid validation report")]
    doc.append(
        (
            "p",
            f"hybridfluid {meta['version']}, {meta['created']}, {meta['platform']}. "
            f"Resolution R = {R}"
            + (" (several: see each case)" if meta["mixed_resolution"] else "")
            + f". Overall: {meta['verdict']}.",
        )
    )
    if quick:
        doc.append(
            (
                "p",
                "QUICK RUN: each case ran to 20 % of its duration; the tolerances were "
                "NOT checked (the values are shown for a smoke test only).",
            )
        )
    doc.append(("h", 2, "Summary"))
    rows = []
    for r in results:
        if r.error is not None:
            rows.append([r.name, "run", "did not finish", "-", "FAIL"])
        for m in r.metrics:
            if not m.detail:
                rows.append([r.name, m.name, m.value_text(), m.tolerance_text(), m.verdict])
    doc.append(("table", ["case", "metric", "value", "tolerance", "pass/fail"], rows))
    doc.append(
        (
            "table",
            ["case", "result", "R", "fluid particles", "wall time"],
            [
                [
                    r.name,
                    r.verdict,
                    str(r.resolution),
                    f"{r.settings.get('fluid particles', 'n/a'):,}"
                    if isinstance(r.settings.get("fluid particles"), int)
                    else "n/a",
                    f"{r.wall_seconds:.1f} s",
                ]
                for r in results
            ],
        )
    )
    doc.append(("h", 2, "Resolution"))
    doc.append(
        (
            "p",
            "R is the number of particle spacings across each case's characteristic length "
            "L (spacing = L / R; particles = fluid volume / (L / R)^3). The tolerances are "
            "the project's promise at the default R = 20. Smaller R runs faster and is "
            "coarser: expect larger errors (the front and eta read particle centres, half a "
            "spacing inside the fluid; kernels are truncated within h = 3 spacings of walls "
            "and the surface). Rerun with 'hybridfluid validate --resolution R' to see the "
            "trend.",
        )
    )
    doc.append(
        (
            "table",
            ["case", "characteristic length", "spacing (m)", "h (m)", "fluid particles"],
            [
                [
                    r.name,
                    r.characteristic_length,
                    _fmt(r.settings.get("spacing (m)")),
                    _fmt(r.settings.get("smoothing_length h (m)")),
                    _fmt(r.settings.get("fluid particles")),
                ]
                for r in results
            ],
        )
    )
    doc.append(("h", 2, "Conventions"))
    doc.append(
        (
            "ul",
            [
                "Percentages are relative errors x 100; a tolerance 'value <= t' passes when "
                "the measured value is at most t. 'info' rows are measured, not checked.",
                "Dam breaks: T = n t sqrt(g / a) with n^2 the column's height over its width: "
                "t sqrt(2 g / a) for n^2 = 2, t sqrt(g / a) for n^2 = 1; tau = t sqrt(g / a) "
                "for the residual height of both. The front Z = x_max / a is the largest x of "
                "the fluid particles; the checked front error is taken after a fitted start "
                "delay for the experiment's gate opening (0 to 10 ms, reported; the error "
                "without it beside it).",
                "Density error: mean over the particles of max(rho / rho0 - 1, 0) "
                "(compression only: free-surface particles read low for want of neighbours).",
                "Reference data: validation/data/*.csv, copies of shared/reference-data with "
                "their '#' header lines (sources, conventions).",
            ],
        )
    )
    for r in results:
        doc += _case_blocks(r)
    return doc


def _case_blocks(r: CaseResult) -> list[Block]:
    out: list[Block] = [("h", 2, f"{r.name}: {r.title}")]
    out.append(("p", f"Result: {r.verdict}. {r.description}"))
    if r.error is not None:
        out.append(("p", f"The run did not finish: {r.error}"))
    out.append(
        (
            "table",
            ["metric", "value", "tolerance", "pass/fail", "definition"],
            [
                [m.name, m.value_text(), m.tolerance_text(), m.verdict, m.definition]
                for m in r.metrics
            ],
        )
    )
    for plot in r.plots:
        out.append(("img", f"{r.name}/{plot.name}.png", plot.caption))
        out.append(("p", plot.caption))
    out.append(("h", 3, "Settings"))
    settings = {**r.settings, "wall time (s)": round(r.wall_seconds, 2)}
    out.append(("table", ["setting", "value"], [[k, _fmt(v)] for k, v in settings.items()]))
    if r.notes:
        out.append(("h", 3, "Notes"))
        out.append(("ul", list(r.notes)))
    if r.tables:
        out.append(("links", [(f"{name}.csv", f"{r.name}/{name}.csv") for name in r.tables]))
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else "n/a"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def _md(doc: list[Block]) -> str:
    lines: list[str] = []
    for block in doc:
        kind = block[0]
        if kind == "h":
            lines += ["#" * block[1] + " " + block[2], ""]
        elif kind == "p":
            lines += [block[1], ""]
        elif kind == "table":
            header, rows = block[1], block[2]

            def cells(row: Sequence[str]) -> str:
                return "| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |"

            lines += [cells(header), "|" + "---|" * len(header)]
            lines += [cells(row) for row in rows]
            lines.append("")
        elif kind == "img":
            lines += [f"![{block[2]}]({block[1]})", ""]
        elif kind == "ul":
            lines += [f"- {item}" for item in block[1]]
            lines.append("")
        elif kind == "links":
            lines += ["Data: " + ", ".join(f"[{t}]({h})" for t, h in block[1]), ""]
    return "\n".join(lines)


_CSS = """body{font-family:system-ui,sans-serif;max-width:72em;margin:2em auto;padding:0 1em;
line-height:1.4}table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;
padding:.25em .5em;text-align:left;vertical-align:top}th{background:#f3f3f3}
img{max-width:100%}.PASS{color:#070;font-weight:bold}.FAIL{color:#b00;font-weight:bold}"""


def _html(doc: list[Block]) -> str:
    e = html.escape
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        "<title>Hybrid Fluid validation report</title>",
        f"<style>{_CSS}</style></head><body>",
    ]
    for block in doc:
        kind = block[0]
        if kind == "h":
            parts.append(f"<h{block[1]}>{e(block[2])}</h{block[1]}>")
        elif kind == "p":
            parts.append(f"<p>{e(block[1])}</p>")
        elif kind == "table":
            head = "".join(f"<th>{e(str(c))}</th>" for c in block[1])
            body = "".join(
                "<tr>"
                + "".join(
                    f'<td class="{e(str(c))}">{e(str(c))}</td>'
                    if c in ("PASS", "FAIL")
                    else f"<td>{e(str(c))}</td>"
                    for c in row
                )
                + "</tr>"
                for row in block[2]
            )
            parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        elif kind == "img":
            parts.append(f'<p><img src="{e(block[1])}" alt="{e(block[2])}"></p>')
        elif kind == "ul":
            parts.append("<ul>" + "".join(f"<li>{e(i)}</li>" for i in block[1]) + "</ul>")
        elif kind == "links":
            links = ", ".join(f'<a href="{e(h)}">{e(t)}</a>' for t, h in block[1])
            parts.append(f"<p>Data: {links}</p>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def _meta(results: Sequence[CaseResult]) -> dict[str, Any]:
    from .. import __version__

    verdicts = [r.passed for r in results]
    if any(v is False for v in verdicts):
        verdict = "FAIL"
    elif results and all(v is True for v in verdicts):
        verdict = "PASS"
    else:
        verdict = "not checked"
    resolutions = sorted({r.resolution for r in results})
    return {
        "version": __version__,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "platform": f"Python {platform.python_version()} on {platform.platform()}",
        "resolution": resolutions[0] if len(resolutions) == 1 else resolutions,
        "mixed_resolution": len(resolutions) > 1,
        "quick": any(r.quick for r in results),
        "verdict": verdict,
    }


def write_summary(results: Sequence[CaseResult], out_dir: Path) -> None:
    """``report.md``, ``report.html`` and ``results.json`` for ``results`` (overwritten)."""
    from ..io import write_json, write_text

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = _meta(results)
    doc = _document(results, meta)
    write_text(out_dir / REPORT_MD, _md(doc))
    write_text(out_dir / REPORT_HTML, _html(doc))
    payload = {
        "hybridfluid_version": meta["version"],
        "created": meta["created"],
        "platform": meta["platform"],
        "resolution": meta["resolution"],
        "quick": meta["quick"],
        "passed": {"PASS": True, "FAIL": False}.get(meta["verdict"]),
        "cases": [
            {
                "name": r.name,
                "title": r.title,
                "passed": r.passed,
                "verdict": r.verdict,
                "error": r.error,
                "resolution": r.resolution,
                "characteristic_length": r.characteristic_length,
                "quick": r.quick,
                "wall_seconds": r.wall_seconds,
                "metrics": [m.to_dict() for m in r.metrics],
                "settings": json.loads(json.dumps(r.settings, default=str)),
                "notes": r.notes,
                "tables": [f"{r.name}/{name}.csv" for name in r.tables],
                "plots": [f"{r.name}/{p.name}.png" for p in r.plots],
            }
            for r in results
        ],
    }
    write_json(out_dir / RESULTS_JSON, payload)


def write_report(results: Sequence[CaseResult], out_dir: Path) -> None:
    """Everything: each case's plots and CSVs, then the report documents."""
    for r in results:
        write_case_files(r, out_dir)
    write_summary(results, out_dir)
