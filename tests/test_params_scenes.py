"""Scene files and parameters: one declaration each, clear errors, derived values apart."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import hybridfluid as hf
from hybridfluid.params import PARAM_SPECS, FluidParams, ParamError, markdown_table, parse_value
from hybridfluid.scenes import SceneError, builtin_scene_names, resolve

ROOT = Path(__file__).resolve().parents[1]


def test_the_four_builtin_scenes():
    assert set(builtin_scene_names()) >= {"dam_break", "double_dam_break", "drop", "deck"}


@pytest.mark.parametrize("name", ["dam_break", "double_dam_break", "drop", "deck"])
def test_builtin_scene_resolves_to_about_20k_particles(name):
    scene = hf.load_scene(name)
    r = resolve(scene)
    assert abs(len(r.positions) - 20000) / 20000 < 0.05
    assert r.params.smoothing_length == pytest.approx(2 * r.spacing)
    lo, hi = np.array(scene.domain_lo), np.array(scene.domain_hi)
    assert np.all(r.positions >= lo) and np.all(r.positions <= hi)
    assert scene.description


@pytest.mark.parametrize("n", [1000, 5000, 100_000])
def test_particles_override_scales_the_scene(n):
    r = resolve(hf.load_scene("dam_break", particles=n))
    assert abs(len(r.positions) - n) / n < 0.1


def test_deck_scene_is_the_decks_setup():
    scene = hf.load_scene("deck")
    r = resolve(scene)
    assert scene.domain_hi == (1.0, 0.7, 0.8)
    assert r.params.eos == "ideal"
    assert r.positions[:, 1].min() >= 0.35  # the upper half
    assert np.all(r.velocities == 0)  # at rest
    # random, not a lattice: spacings along x are not all equal
    assert len(np.unique(np.round(np.diff(np.sort(r.positions[:, 0])), 9))) > 100


def test_derived_values_are_derived_not_written_back():
    scene = hf.load_scene("dam_break", particles=3000)
    r = resolve(scene)
    assert "smoothing_length" not in scene.params and "particle_mass" not in scene.params
    assert set(r.derived) >= {"smoothing_length", "particle_mass", "sound_speed"}
    g = 9.81
    fluid_top = 0.6
    assert r.params.sound_speed == pytest.approx(10 * math.sqrt(2 * g * fluid_top), rel=0.03)


def test_given_values_win_over_derived():
    r = resolve(hf.load_scene("dam_break", particles=3000, smoothing_length=0.05, sound_speed=20))
    assert r.params.smoothing_length == 0.05 and r.params.sound_speed == 20
    assert "smoothing_length" not in r.derived


def test_mass_gives_rest_density_in_the_lattice_interior():
    sim = hf.Simulation(hf.load_scene("dam_break", particles=8000))
    sim.step(1)
    x, rho = sim.state.x, sim.state.rho
    h = sim.params.smoothing_length
    interior = (x[:, 0] > h) & (x[:, 0] < 0.3 - h) & (x[:, 1] > h) & (x[:, 1] < 0.6 - h)
    interior &= (x[:, 2] > h) & (x[:, 2] < 0.4 - h)
    assert interior.sum() > 100
    assert np.median(rho[interior]) == pytest.approx(1000.0, rel=2e-3)


def write(tmp_path, text: str) -> Path:
    p = tmp_path / "scene.toml"
    p.write_text(text)
    return p


GOOD = """
name = "box"
particles = 500
[domain]
hi = [0.5, 0.5, 0.5]
[[fluid]]
shape = "box"
lo = [0.0, 0.0, 0.0]
hi = [0.2, 0.2, 0.2]
[params]
viscosity = 0.2
"""


def test_user_scene_file_by_path(tmp_path):
    scene = hf.load_scene(write(tmp_path, GOOD))
    assert scene.name == "box" and scene.params["viscosity"] == 0.2
    assert scene.source.endswith("scene.toml")


@pytest.mark.parametrize(
    "edit, words",
    [
        (("viscosity = 0.2", "viscosityy = 0.2"), ["viscosityy", "Did you mean", "viscosity"]),
        (("viscosity = 0.2", "viscosity = -1.0"), ["viscosity", "-1", "[0, 10000]"]),
        (("viscosity = 0.2", 'viscosity = "thick"'), ["viscosity", "thick", "number"]),
        (("viscosity = 0.2", 'eos = "stiff"'), ["eos", "stiff", "'ideal', 'tait'"]),
        (("particles = 500", "particles = 0"), ["particles", "out of range"]),
        (("particles = 500", "particle = 500"), ["particle", "Did you mean"]),
        (('shape = "box"', 'shape = "cone"'), ["fluid[0].shape", "cone"]),
        (('shape = "box"', 'shape = "box"\ncolour = 1'), ["colour", "fluid[0]"]),
        (
            ("hi = [0.2, 0.2, 0.2]", "hi = [0.9, 0.2, 0.2]"),
            ["fluid[0]", "not inside the domain [0.0, 0.0, 0.0]..[0.5, 0.5, 0.5]"],
        ),
        (("hi = [0.5, 0.5, 0.5]", "hi = [0.5, 0.5]"), ["domain.hi", "three numbers"]),
        (("[params]", "[params\n"), ["not valid TOML"]),
    ],
)
def test_bad_scene_files_name_the_key(tmp_path, edit, words):
    path = write(tmp_path, GOOD.replace(*edit, 1))
    with pytest.raises(SceneError) as err:
        hf.load_scene(path)
    for w in words:
        assert w in str(err.value)


def test_unknown_scene_and_missing_file(tmp_path):
    with pytest.raises(SceneError, match="dam_brake.*Did you mean 'dam_break'"):
        hf.load_scene("dam_brake")
    with pytest.raises(SceneError, match="not found"):
        hf.load_scene(tmp_path / "nope.toml")


def test_bad_override_names_key_and_range():
    with pytest.raises(SceneError, match=r"rest_density.*out of range.*\[1, 100000\]"):
        hf.load_scene("dam_break", rest_density=0.0)
    with pytest.raises(SceneError, match="unknown scene key or parameter 'gravityy'"):
        hf.load_scene("dam_break", gravityy=1)


def test_toml_round_trip_with_derived_table(tmp_path):
    scene = hf.load_scene("drop", particles=4000, viscosity=0.3)
    text = scene.to_toml(derived=resolve(scene).derived)
    assert "[derived]" in text
    again = hf.load_scene(write(tmp_path, text))
    assert again.to_dict() == scene.to_dict()
    assert len(resolve(again).positions) == len(resolve(scene).positions)


def test_params_replace_validates_and_keeps_the_old():
    p = resolve(hf.load_scene("dam_break", particles=1000)).params
    with pytest.raises(ParamError, match="gas_constant"):
        p.replace(gas_constant=-5)
    q = p.replace(viscosity=1.5, gravity=[0, -1, 0])
    assert q.viscosity == 1.5 and q.gravity == (0.0, -1.0, 0.0) and p.viscosity == 2.0


@pytest.mark.parametrize(
    "name, text, value",
    [
        ("clamp_pressure", "off", False),
        ("clamp_pressure", "TRUE", True),
        ("gravity", "0,-3.7,0", (0.0, -3.7, 0.0)),
        ("eos", "ideal", "ideal"),
        ("substeps", "8", 8),
        ("time_step", "1e-4", 1e-4),
    ],
)
def test_parse_value(name, text, value):
    assert parse_value(name, text) == value


@pytest.mark.parametrize("name, text", [("substeps", "2.5"), ("gravity", "1,2"), ("eos", "x")])
def test_parse_value_rejects(name, text):
    with pytest.raises(ParamError, match=name):
        parse_value(name, text)


def test_every_declaration_is_complete_and_its_default_valid():
    for name, spec in PARAM_SPECS.items():
        assert spec.help and spec.group, name
        if not spec.derived:
            from hybridfluid.params import validate_value

            validate_value(name, spec.default)  # raises if the default is out of range
    fields = set(FluidParams.__dataclass_fields__)
    assert fields == set(PARAM_SPECS)


def test_docs_parameter_table_matches_the_declarations():
    doc = (ROOT / "docs" / "parameters.md").read_text()
    assert markdown_table() in doc, "regenerate: hybridfluid params --markdown"


def test_ranges_over_decades_have_log_sliders():
    """The panel's sliders are logarithmic where a range spans more than two decades (low >
    0 and high / low > 100; viscosity too, whose range starts at 0 and spans 1e4 Pa s): on
    a linear slider the usual values would crowd into its first pixel."""
    linear = [
        s.name
        for s in PARAM_SPECS.values()
        if s.kind in ("float", "int", "vec3")
        and s.low is not None
        and s.high is not None
        and s.low > 0
        and s.high / s.low > 100
        and not s.log
    ]
    assert linear == [], f"spans decades on a linear slider: {linear}"
    assert PARAM_SPECS["viscosity"].log
