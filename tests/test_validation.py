"""Tests of the validation package and ``hybridfluid validate``.

Fast: the reference series and time scales, the case scenes, the report writer on a
hand-built result, the command's usage errors and listing, one --quick end-to-end run.
Slow (``-m slow``): every case at a coarse resolution (the dam breaks at the default R = 20,
the coarsest at which their columns hold the tolerance), held to the stated tolerances.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hybridfluid.cli import main
from hybridfluid.scenes import builtin_scene_names, load_scene, resolve
from hybridfluid.validation import (
    CASES,
    DEFAULT_RESOLUTION,
    QUICK_FRACTION,
    CaseResult,
    Metric,
    Panel,
    Plot,
    Series,
    Shape,
    run_validation,
)
from hybridfluid.validation.cases import particles_for
from hybridfluid.validation.reference import (
    dam_break_tau,
    dam_break_time,
    poiseuille_series,
    read_reference,
    reference_names,
)
from hybridfluid.validation.report import write_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
A = 0.05715


# --- reference data and conventions ---------------------------------------------------------


def test_series_matches_the_csv_columns():
    ref = read_reference("poiseuille_morris1997_series.csv")
    F, L, nu = 2e-4, 1e-3, 1e-6
    y = ref["y_m"]
    columns = [c for c in ref.columns if c.startswith("u_t")]
    assert len(columns) == 5
    for column in columns:
        t = float(column[3:-1])
        u = poiseuille_series(y, t, F=F, L=L, nu=nu)
        np.testing.assert_allclose(u, ref[column], rtol=1e-3, atol=1e-12, err_msg=column)
    steady = poiseuille_series(y, 100.0, F=F, L=L, nu=nu)
    np.testing.assert_allclose(steady, ref["u_steady"], rtol=1e-3, atol=1e-12)
    # the comparison has teeth: one term of the series is visibly off at early times
    one_term = poiseuille_series(y, 0.0225, F=F, L=L, nu=nu, terms=1)
    assert np.max(np.abs(one_term - ref["u_t0.0225s"])) > 1e-3 * ref["u_t0.0225s"].max()
    # u_max = F L^2 / (8 nu), as the header says
    assert poiseuille_series(L / 2, 100.0, F=F, L=L, nu=nu) == pytest.approx(2.5e-5, rel=1e-6)


def test_dam_break_time_scales():
    g = 9.81
    # n^2 = 2: T = t sqrt(2 g / a); n^2 = 1: T = t sqrt(g / a); tau = t sqrt(g / a) for both
    assert float(dam_break_time(0.1, A, 2)) == pytest.approx(0.1 * math.sqrt(2 * g / A))
    assert float(dam_break_time(0.1, A, 2)) == pytest.approx(1.8529, abs=1e-4)
    assert float(dam_break_time(0.1, A, 1)) == pytest.approx(1.3102, abs=1e-4)
    assert float(dam_break_tau(0.1, A)) == pytest.approx(1.3102, abs=1e-4)
    # the cases run to T = 3.3 (n2) and 3.2 (n1) on their own time scales
    assert CASES["dam_break_n2"].duration == pytest.approx(3.3 / math.sqrt(2 * g / A))
    assert CASES["dam_break_n1"].duration == pytest.approx(3.2 / math.sqrt(g / A))
    # and the data say the same
    assert "sqrt(2g/a)" in " ".join(read_reference("martin_moyce_1952_n2_front_table2.csv").header)
    n1 = " ".join(read_reference("martin_moyce_1952_n1_front.csv").header)
    assert "t*sqrt(g/a) for n=1" in n1
    assert "NO factor n" in " ".join(
        read_reference("martin_moyce_1952_n2_height_table6.csv").header
    )


def test_reference_files_are_shipped_with_their_headers():
    names = reference_names()
    assert len(names) == 6
    for name in names:
        ref = read_reference(name)
        assert ref.header and any("Martin" in h or "Morris" in h for h in ref.header), name
        assert all(len(c) > 5 for c in ref.columns.values())


# --- the case scenes --------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(CASES))
def test_case_scene_loads_and_resolves(name):
    scene_name = CASES[name].scene_name  # validate_NAME, or another case's scene
    assert scene_name.startswith("validate_") and scene_name in builtin_scene_names()
    base = load_scene(scene_name)
    flip = name.startswith("flip_")  # the FLIP/APIC solver's cases: no boundary particles
    assert base.params["solver"] == ("flip" if flip else "accurate")
    scene = CASES[name].scene(DEFAULT_RESOLUTION)
    r = resolve(scene)
    L = CASES[name].characteristic_length(scene)
    # R spacings across the characteristic length
    assert r.spacing == pytest.approx(L / DEFAULT_RESOLUTION, rel=0.02)
    assert (len(r.boundary) == 0) if flip else (len(r.boundary) > 0)
    # the file's own particle count is the one of R = 20
    assert scene.particles == base.particles


def test_particle_counts_follow_the_resolution():
    case = CASES["dam_break_n2"]
    scene = case.scene(12)
    assert scene.particles == particles_for(scene, A, 12) == round(1.2 * 12**3)
    pos = resolve(scene).positions
    assert len(pos) == 12 * 24 * 7  # a x 2a x 0.6a at a/12
    assert CASES["obstacle"].scene(20).particles == 3 * 20**3 // 8  # R across 2a
    assert CASES["hydrostatic"].scene(20).particles == 2000


def test_poiseuille_domain_follows_the_resolution():
    case = CASES["poiseuille"]
    for R in (8, 20, 30):
        scene = case.scene(R)
        L = 1e-3
        length = 10 * L / R
        assert scene.domain_hi[0] == pytest.approx(length)
        assert scene.domain_hi[2] == pytest.approx(length)
        assert scene.domain_hi[1] == pytest.approx(L)
        assert scene.periodic == (True, False, True)
        r = resolve(scene)
        assert len(r.positions) == 100 * R
        assert r.spacing == pytest.approx(L / R)
    # at R = 20 it is the file's geometry
    base = load_scene("validate_poiseuille")
    assert case.scene(20).domain_hi == pytest.approx(base.domain_hi)


# --- the report ---------------------------------------------------------------------------------


def _hand_built(name: str, value: float) -> CaseResult:
    t = np.linspace(0.0, 1.0, 11)
    r = CaseResult(
        name=name,
        title=f"A hand-built case {name}",
        description="Made in a test.",
        resolution=8,
        characteristic_length="L = 1 m",
        metrics=[
            Metric("error", value, "%", 1.0, short="error", definition="made up"),
            Metric("information", 3.0),
        ],
        settings={"fluid particles": 123, "spacing (m)": 0.125, "solver": "accurate"},
        tables={"series": {"t_s": t, "y": t**2}},
        plots=[
            Plot(
                "curves",
                "Two panels.",
                [
                    Panel("a", "t", "y", [Series("sim", t, t**2), Series("ref", t, t, "markers")]),
                    Panel(
                        "b",
                        "x",
                        "y",
                        [Series("", t, t, "points")],
                        shapes=[
                            Shape("rect", (0, 0), (1, 1)),
                            Shape("circle", (0.5, 0.5), radius=0.2),
                        ],
                        equal_aspect=True,
                        hlines=[(0.5, "tolerance")],
                    ),
                ],
            )
        ],
        notes=["a note"],
        wall_seconds=1.5,
    )
    return r


def test_gate_delay_recovers_a_late_start_and_never_advances():
    from hybridfluid.validation.cases import GATE_DELAY_MAX, gate_delay

    scale = 18.5  # T per second (n^2 = 2, a = 2.25 in)
    T = np.linspace(0.0, 3.5, 71)
    Z = 1.0 + 0.35 * T**1.5
    T_ref = np.linspace(0.4, 3.0, 12)
    late = 0.004  # the data started 4 ms late
    Z_ref = 1.0 + 0.35 * np.clip(T_ref - late * scale, 0.0, None) ** 1.5
    dt, err = gate_delay(T, Z, T_ref, Z_ref, scale, 3.0)
    assert dt == pytest.approx(late, abs=1e-4)
    assert err < 0.01
    # data ahead of the simulation: no negative delay is fitted
    Z_ahead = 1.0 + 0.35 * (T_ref + 0.1) ** 1.5
    dt, err = gate_delay(T, Z, T_ref, Z_ahead, scale, 3.0)
    assert dt == 0.0 and err > 0.05
    # a delay past the bound is not reached
    Z_far = 1.0 + 0.35 * np.clip(T_ref - 2 * GATE_DELAY_MAX * scale, 0.0, None) ** 1.5
    dt, _ = gate_delay(T, Z, T_ref, Z_far, scale, 3.0)
    assert dt == pytest.approx(GATE_DELAY_MAX)


def test_report_writer(tmp_path):
    good, bad = _hand_built("good", 0.5), _hand_built("bad", 2.0)
    assert good.passed is True and bad.passed is False
    write_report([good, bad], tmp_path)
    for name in ("good", "bad"):
        png = tmp_path / name / "curves.png"
        assert png.read_bytes()[:8] == PNG_MAGIC
        csv = (tmp_path / name / "series.csv").read_text().splitlines()
        assert csv[0].startswith("#") and csv[1] == "t_s,y" and len(csv) == 13
    md = (tmp_path / "report.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| good |")]
    assert any("| PASS |" in row and "0.5 %" in row and "<= 1 %" in row for row in rows), rows
    rows = [line for line in md.splitlines() if line.startswith("| bad |")]
    assert any("| FAIL |" in row and "2 %" in row for row in rows), rows
    assert "Overall: FAIL" in md
    assert "![Two panels.](good/curves.png)" in md
    page = (tmp_path / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>")
    assert '<img src="bad/curves.png"' in page
    assert '<td class="FAIL">FAIL</td>' in page and '<td class="PASS">PASS</td>' in page
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["passed"] is False
    assert [c["passed"] for c in data["cases"]] == [True, False]
    assert data["cases"][1]["metrics"][0]["verdict"] == "FAIL"
    assert data["cases"][0]["plots"] == ["good/curves.png"]


def test_metric_and_result_verdicts():
    assert Metric("m", 0.0, tolerance=0.0).passed is True  # leaks: 0 <= 0
    assert Metric("m", 1.0, tolerance=0.0).passed is False
    assert Metric("m", None, tolerance=1.0).passed is False
    assert Metric("m", float("nan"), tolerance=1.0).passed is False
    assert Metric("m", 5.0).verdict == "info"
    assert Metric("m", 5.0, tolerance=1.0, checked=False).verdict == "not checked"
    r = _hand_built("x", 0.4)
    assert r.summary_line() == "x: PASS (error 0.4 %) 1.5 s"
    # a NumPy value over its tolerance fails the case too (np.False_ is not False: the
    # hydrostatic case's bottom pressure, a NumPy float, once passed a case it failed)
    assert Metric("m", np.float64(2.0), tolerance=1.0).passed is False
    bad = _hand_built("y", np.float64(4.36))
    assert bad.passed is False and bad.summary_line().startswith("y: FAIL")
    r.error = "simulation blew up at step 3"
    assert r.passed is False and "did not finish" in r.summary_line()


# --- the command ------------------------------------------------------------------------------


def test_cli_list(capsys):
    assert main(["validate", "--list"]) == 0
    out = capsys.readouterr().out
    for name in CASES:
        assert any(line.split()[:1] == [name] for line in out.splitlines()), out


def test_cli_unknown_case(capsys, tmp_path):
    assert main(["validate", "hydrostatic", "hydrostatik", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "'hydrostatik'" in err and "Did you mean 'hydrostatic'" in err
    assert all(name in err for name in CASES)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("value", ["1", "3", "201", "x"])
def test_cli_bad_resolution(capsys, value):
    assert main(["validate", "--resolution", value]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hybridfluid: error:") and "--resolution" in err
    assert len(err.splitlines()) == 1
    if value != "x":
        assert "4 to 200" in err


def test_cli_resolution_the_solver_refuses(capsys, tmp_path):
    """0.6a of periodic z is under 2.5 h at R = 12: refused before any case runs, with the
    smallest resolution that works."""
    out = tmp_path / "r"
    assert (
        main(["validate", "hydrostatic", "dam_break_n2", "--resolution", "12", "--out", str(out)])
        == 2
    )
    err = capsys.readouterr().err
    assert "'dam_break_n2' cannot run at resolution 12" in err and "periodic axis z" in err
    assert "runs from resolution 13 on" in err
    assert not (out / "report.md").exists()


def test_cli_quick_end_to_end(capsys, tmp_path):
    """The cheapest case at R = 6 for 20 % of its time: the whole pipeline, no tolerance."""
    out = tmp_path / "rep"
    assert (
        main(["validate", "hydrostatic", "--quick", "--resolution", "6", "-q", "--out", str(out)])
        == 0
    )
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("hydrostatic: not checked (bottom pressure")
    data = json.loads((out / "results.json").read_text())
    assert data["quick"] is True and data["passed"] is None
    case = data["cases"][0]
    quick_end = QUICK_FRACTION * CASES["hydrostatic"].SETTLE_TIME
    assert case["settings"]["simulated time (s)"] == pytest.approx(quick_end)
    assert case["settings"]["resolution R"] == 6
    assert (out / "hydrostatic" / "profile.png").read_bytes()[:8] == PNG_MAGIC
    settling = np.loadtxt(out / "hydrostatic" / "settling.csv", delimiter=",", skiprows=2)
    assert settling[-1, 0] == pytest.approx(quick_end) and np.isfinite(settling).all()
    md = (out / "report.md").read_text()
    assert "QUICK RUN" in md and "NOT checked" in md


def test_dam_break_quick_measures_front_and_height(tmp_path):
    """A --quick n^2 = 1 dam break: the series start at the lattice (particle centres half
    a spacing inside the column), the front moves out, four snapshots."""
    R = 13
    (r,) = run_validation(["dam_break_n1"], R, tmp_path, progress=False, quick=True)
    assert r.error is None and r.passed is None
    front = r.tables["front"]
    assert front["T"][0] == 0.0 and front["T"][-1] == pytest.approx(0.2 * 3.2)
    np.testing.assert_allclose(np.diff(front["T"])[:-1], 0.05, atol=1e-9)  # then to T_end
    assert front["Z"][0] == pytest.approx(1 - 0.5 / R, abs=1e-6)
    assert front["H"][0] == pytest.approx(1 - 0.5 / R, abs=1e-6)
    assert front["Z"][-1] > front["Z"][0] and front["H"][-1] < front["H"][0]
    assert front["t_s"][-1] == pytest.approx(0.2 * 3.2 / math.sqrt(9.81 / A))
    snapshots = next(p for p in r.plots if p.name == "snapshots")
    assert [p.title for p in snapshots.panels] == ["T = 0.00", "T = 0.20", "T = 0.45", "T = 0.64"]
    assert (tmp_path / "dam_break_n1" / "front.png").read_bytes()[:8] == PNG_MAGIC


# --- the cases at a coarse resolution, held to the tolerances -------------------------------

SLOW_CASES = [
    ("hydrostatic", 20),  # the fit band [2h, H - 2h] needs R > 12; 2000 particles
    # the dam breaks at the default R (9,600 and 4,800 particles; 35 s and 17 s): periodic
    # z (0.6a) needs R >= 13, and at R = 13 the n^2 = 1 column (13 x 13 particles) runs
    # behind the data (0.185 off; n^2 = 2 passes there, 0.086)
    ("dam_break_n2", 20),
    ("dam_break_n1", 20),
    ("poiseuille", 12),
    ("obstacle", 12),
    ("flip_hydrostatic", 20),  # the FLIP/APIC solver's: 2000 particles, 20 s
    ("flip_volume", 20),  # 3000 particles for 10 s: 150 s
]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "resolution"), SLOW_CASES)
def test_case_meets_its_tolerances(tmp_path, name, resolution):
    (result,) = run_validation([name], resolution, tmp_path, progress=False)
    table = "\n".join(
        f"  {m.name}: {m.value_text()} (tolerance {m.tolerance_text()}, {m.verdict})"
        for m in result.metrics
    )
    assert result.error is None, result.error
    assert result.passed is True, f"{name} at R = {resolution}:\n{table}"
