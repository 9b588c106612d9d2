"""The import rules of the package, as a test (read from the source, not imported):

- the core (simulation, solvers, backends, scenes, parameters, the shared services) imports
  nothing from the front ends: ``io``, ``viewer``, ``cli``, ``render``, ``session``,
  ``replay``, ``validation``, ``bench``;
- no backend imports another: the Numba modules (``backends/numba_*``,
  ``solver/<method>/numba.py``) nothing of Warp's, the Warp modules nothing of Numba's
  backend;
- a solver's folder imports only its own modules, the solvers' shared pieces
  (``solver.base``, ``solver.timestep``) and the shared services (grid, kernels, params,
  state, walls, pointer, the backends' shared kernels and contract), never another
  solver, the simulation, the scenes or a backend's class.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "hybridfluid"

FRONT_ENDS = (
    "__main__",
    "io",
    "viewer",
    "cli",
    "render",
    "session",
    "replay",
    "validation",
    "bench",
)
SHARED_SERVICES = {
    "hybridfluid.grid",
    "hybridfluid.kernels",
    "hybridfluid.params",
    "hybridfluid.state",
    "hybridfluid.walls",
    "hybridfluid.pointer",
    "hybridfluid.backends.base",
    "hybridfluid.backends.numba_kernels",
    "hybridfluid.backends.numba_walls",
    "hybridfluid.backends.warp_kernels",
    "hybridfluid.solver.base",
    "hybridfluid.solver.timestep",
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """The hybridfluid modules ``path`` imports (relative imports resolved; ``from x import
    y`` counts as x.y where x.y is a module, else as x)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")
                parent = parent[: len(parent) - (node.level - 1)]
                base = ".".join(parent + ([base] if base else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                is_module = (SRC / sub.replace(".", "/")).with_suffix(".py").exists() or (
                    SRC / sub.replace(".", "/")
                ).is_dir()
                out.add(sub if is_module else base)
    return out


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _is_front_end(module: str) -> bool:
    return any(
        module == f"hybridfluid.{f}" or module.startswith(f"hybridfluid.{f}.") for f in FRONT_ENDS
    )


def _is_numba_backend(module: str) -> bool:
    last = module.rpartition(".")[2]
    return module.startswith("hybridfluid.backends.numba_") or (
        module.startswith("hybridfluid.solver.") and last == "numba"
    )


def _is_warp_backend(module: str) -> bool:
    last = module.rpartition(".")[2]
    return module.startswith("hybridfluid.backends.warp_") or (
        module.startswith("hybridfluid.solver.") and last == "warp"
    )


def test_the_rules_see_the_package():
    # the rules below would pass vacuously on an empty or misread tree
    assert len(MODULES) > 40
    assert "hybridfluid.simulation" in MODULES and "hybridfluid.solver.pbf.numba" in MODULES
    assert "hybridfluid.solver.base" in _imports(MODULES["hybridfluid.solver.pbf.solver"])


@pytest.mark.parametrize("module", [m for m in MODULES if not _is_front_end(m)])
def test_the_core_imports_no_front_end(module):
    bad = sorted(m for m in _imports(MODULES[module]) if _is_front_end(m))
    assert not bad, f"{module} imports {bad}"


@pytest.mark.parametrize(
    "module", [m for m in MODULES if _is_numba_backend(m) or _is_warp_backend(m)]
)
def test_no_backend_imports_another(module):
    imports = _imports(MODULES[module])
    other = _is_warp_backend if _is_numba_backend(module) else _is_numba_backend
    bad = sorted(m for m in imports if other(m))
    if _is_numba_backend(module):
        bad += sorted(m for m in imports if m == "warp" or m.startswith("warp."))
    assert not bad, f"{module} imports {bad}"


SOLVER_FOLDERS = sorted(
    p.name for p in (PACKAGE / "solver").iterdir() if p.is_dir() and (p / "__init__.py").exists()
)


def test_every_method_has_its_folder():
    assert {"wcsph", "pbf", "accurate"} <= set(SOLVER_FOLDERS)


@pytest.mark.parametrize("method", SOLVER_FOLDERS)
def test_a_solver_folder_imports_only_the_shared_services(method):
    own = f"hybridfluid.solver.{method}"
    for module, path in MODULES.items():
        if not (module == own or module.startswith(own + ".")):
            continue
        bad = sorted(
            m
            for m in _imports(path)
            if m.startswith("hybridfluid")
            and not (m == own or m.startswith(own + "."))
            and m not in SHARED_SERVICES
        )
        assert not bad, f"{module} imports {bad}"
