"""The contracts of the method slices: every registered solver and both backends have what
:mod:`hybridfluid.solver.base` and :mod:`hybridfluid.backends.base` declare; and a solver
that lives outside the package (``tests/solvers/ballistic``, a folder of its own, made a
solver by one ``register`` call) runs through the simulation, the scenes and the frame
files with no line changed elsewhere."""

from __future__ import annotations

import typing

import numpy as np
import pytest

import hybridfluid as hf
from hybridfluid import params as hp
from hybridfluid import solver as hs
from hybridfluid.backends import make_backend
from hybridfluid.backends.base import Backend, ResidentBackend
from hybridfluid.io.frames import scene_spacing
from hybridfluid.solver.base import Solver
from solvers.ballistic import Ballistic


def _members(protocol: type) -> set[str]:
    names = set(getattr(protocol, "__annotations__", {}))
    names |= {n for n, v in vars(protocol).items() if callable(v) or isinstance(v, classmethod)}
    return {n for n in names if not n.startswith("_")}


@pytest.mark.parametrize("name", sorted(hs.SOLVERS))
def test_every_registered_solver_meets_the_solver_contract(name):
    cls = hs.SOLVERS[name]
    assert cls.name == name
    missing = sorted(m for m in _members(Solver) if not hasattr(cls, m) and m != "guarded")
    assert not missing, f"{name} lacks {missing}"
    assert set(cls.backends) <= {"numba", "warp"}
    assert cls.density_kernel in ("poly6", "wendland")
    assert 1.2 <= cls.h_over_spacing <= 5.0


def test_the_numba_backend_meets_the_backend_contract():
    b = make_backend("numba", 10, np.float32)
    assert isinstance(b, Backend)
    assert not b.resident and not isinstance(b, ResidentBackend)


def test_the_warp_backend_meets_the_resident_backend_contract():
    pytest.importorskip("warp", reason="warp-lang is not installed")
    b = make_backend("warp", 10, np.float32, device="cpu")
    assert isinstance(b, ResidentBackend) and b.resident


def test_a_solver_without_warp_kernels_is_refused_on_warp_by_name():
    pytest.importorskip("warp", reason="warp-lang is not installed")
    b = make_backend("warp", 10, np.float32, device="cpu")
    with pytest.raises(hf.ParamError, match="solver 'ballistic' runs on the numba backend"):
        Ballistic(b, None, None)


@pytest.fixture
def ballistic():
    """The ballistic solver registered for one test (and unregistered after it)."""
    spec = hp.PARAM_SPECS["solver"]
    hs.register(Ballistic)
    yield Ballistic
    del hs.SOLVERS["ballistic"]
    hp.PARAM_SPECS["solver"] = spec


def test_register_makes_a_new_solver_a_choice_of_the_solver_parameter(ballistic):
    assert "ballistic" in hp.PARAM_SPECS["solver"].choices
    assert hp.validate_value("solver", "ballistic") == "ballistic"


def test_unregistered_solver_is_refused_with_the_choices():
    with pytest.raises(hf.ParamError, match="solver = 'ballistic': expected one of 'wcsph'"):
        hp.validate_value("solver", "ballistic")


def test_a_solver_in_its_own_folder_runs_through_scene_simulation_and_frames(ballistic, tmp_path):
    scene = hf.load_scene(
        "dam_break", particles=500, solver="ballistic", time_step=1e-3, precision="f64"
    )
    sim = hf.Simulation(scene)
    # the scene asked the class for its smoothing length (2.5 spacings, not WCSPH's 2)
    assert sim.params.smoothing_length == pytest.approx(2.5 * sim.spacing)
    x0 = sim.state.x.copy()
    n, dt = 20, 1e-3
    assert sim.step(n) == n
    # symplectic Euler from rest: x_n = x_0 + g dt^2 n (n + 1) / 2, v_n = n g dt
    g = np.array(sim.params.gravity)
    fall = g * dt * dt * n * (n + 1) / 2
    assert x0[:, 1].min() + fall[1] > 0.0  # no particle reached the floor
    np.testing.assert_allclose(sim.state.x - x0, np.broadcast_to(fall, x0.shape), atol=1e-12)
    np.testing.assert_allclose(sim.state.v, np.broadcast_to(n * g * dt, x0.shape), atol=1e-12)
    assert sim.time == pytest.approx(n * dt)
    assert sim.guarded is None
    # the frame files' reader asks the class too: h over 2.5 is the spacing
    toml = {"params": {"solver": "ballistic", "smoothing_length": sim.params.smoothing_length}}
    assert scene_spacing(toml, "scene.toml") == pytest.approx(sim.spacing)


def test_solver_protocol_lists_what_the_simulation_asks():
    # a guard against the contract drifting from its users: each member is a real name
    hints = typing.get_type_hints(Solver, include_extras=False)
    members = {"name", "backends", "density_kernel", "h_over_spacing", "obstacles", "periodic"}
    assert members <= set(hints)
    assert {"substep", "check_params", "likely_cause", "check_scene"} <= _members(Solver)
