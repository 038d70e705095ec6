"""The import rules of ../shared/design/ARCHITECTURE.md, checked by parsing every module with ``ast``.

| room        | must not import                                   |
| solver      | drivers, simulators, procedures, service, cli     |
| drivers     | procedures, service, simulators, cli              |
| procedures  | service, cli (and simulators)                     |
| service     | cli (and simulators)                              |

Only tests/, bench/, simulators/ itself and the simulator entry point cli/sim_commands.py may
import ``simulators``. ``solver`` uses numpy, scipy, OpenCV, pydantic and isal (inflate) besides the standard
library. web/ holds no Python: it talks to the service over HTTP only.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path, PurePosixPath

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOMS = ("solver", "drivers", "simulators", "procedures", "service", "cli")
SKIP_DIRS = {".venv", "venv", ".git", "__pycache__", "build", "dist", ".pytest_cache", "node_modules"}

FORBIDDEN = {
    "solver": {"drivers", "simulators", "procedures", "service", "cli"},
    "drivers": {"procedures", "service", "simulators", "cli"},
    "procedures": {"service", "cli"},
    "service": {"cli"},
}
SIMULATOR_ROOMS = {"tests", "bench", "simulators"}
SIMULATOR_ENTRY_POINTS = {"cli/sim_commands.py"}
SOLVER_THIRD_PARTY = {"numpy", "scipy", "cv2", "pydantic", "pydantic_core", "isal"}  # isal: ISA-L's zlib inflate for PNG frames


def _package_of(rel: PurePosixPath) -> list[str]:
    """The package a module file belongs to (what a relative import of level 1 refers to)."""
    return list(rel.parts[:-1])


def imports_of(source: str, rel: str | PurePosixPath) -> list[tuple[str, int]]:
    """Absolute dotted names (with line numbers) a module imports: import, from-import (relative
    ones resolved), and importlib.import_module / __import__ with a literal name."""
    rel = PurePosixPath(rel)
    tree = ast.parse(source, filename=str(rel))
    found: list[tuple[str, int]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                package = _package_of(rel)
                up = node.level - 1
                base = package[: len(package) - up] if up <= len(package) else []
                prefix = [*base, *(node.module.split(".") if node.module else [])]
            else:
                prefix = node.module.split(".")
            if prefix:
                found.append((".".join(prefix), node.lineno))
            # ``from pkg import name`` may import the submodule pkg.name.
            found += [(".".join([*prefix, alias.name]), node.lineno) for alias in node.names if alias.name != "*"]
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
            first = node.args[0]
            if name in ("import_module", "__import__") and isinstance(first, ast.Constant) \
                    and isinstance(first.value, str) and not first.value.startswith("."):
                found.append((first.value, node.lineno))
    return found


def _may_import_simulators(rel: PurePosixPath) -> bool:
    return rel.parts[0] in SIMULATOR_ROOMS or str(rel) in SIMULATOR_ENTRY_POINTS


def violations(rel: str | PurePosixPath, source: str) -> list[str]:
    """Every breach of the import rules in one module, given by its path relative to the repo."""
    rel = PurePosixPath(rel)
    room = rel.parts[0] if len(rel.parts) > 1 else ""
    try:
        names = imports_of(source, rel)
    except SyntaxError as exc:
        return [f"{rel}: cannot parse: {exc}"]
    found = []
    for name, line in names:
        top = name.split(".")[0]
        if top in FORBIDDEN.get(room, set()):
            found.append(f"{rel}:{line}: {room}/ must not import {name}")
        elif top == "simulators" and not _may_import_simulators(rel):
            found.append(f"{rel}:{line}: only tests/, bench/ and cli/sim_commands.py may import {name}")
        elif room == "solver" and top not in SOLVER_THIRD_PARTY and top != "solver" \
                and top not in sys.stdlib_module_names and top != "__future__":
            found.append(f"{rel}:{line}: solver/ may use numpy, scipy, OpenCV, pydantic and isal, not {name}")
    return sorted(set(found))


def _python_files() -> list[PurePosixPath]:
    files = []
    for path in REPO.rglob("*.py"):
        rel = path.relative_to(REPO)
        if any(part in SKIP_DIRS or part.endswith(".egg-info") for part in rel.parts[:-1]):
            continue
        files.append(PurePosixPath(rel.as_posix()))
    return sorted(files)


# --- the repository --------------------------------------------------------------------

def test_the_checker_sees_the_repo():
    files = {str(f) for f in _python_files()}
    for expected in ("solver/frames.py", "solver/planning.py", "solver/dataset.py", "simulators/scene.py",
                     "cli/sim_commands.py", "tests/test_architecture.py"):
        assert expected in files
    assert not any(f.startswith(".venv/") for f in files)


@pytest.mark.parametrize("room", ROOMS)
def test_room_import_rules(room):
    found = []
    for rel in _python_files():
        if rel.parts[0] == room:
            found += violations(rel, (REPO / rel).read_text(encoding="utf-8"))
    assert not found, "\n".join(found)


def test_only_tests_bench_and_entry_point_import_simulators():
    found = []
    for rel in _python_files():
        if rel.parts[0] not in ROOMS:  # the rooms are checked above, this covers scripts, top-level files
            found += [v for v in violations(rel, (REPO / rel).read_text(encoding="utf-8")) if "simulators" in v]
    assert not found, "\n".join(found)


def test_web_holds_no_python():
    web = REPO / "web"
    assert web.is_dir(), "web/ (the technician UI's static files) is missing"
    offenders = []
    for path in web.rglob("*"):
        if not path.is_file():
            continue
        if path.suffix in (".py", ".pyc", ".pyw", ".pyi"):
            offenders.append(path)
            continue
        with path.open("rb") as fh:
            head = fh.read(64)
        if head.startswith(b"#!") and b"python" in head.split(b"\n", 1)[0]:
            offenders.append(path)
    assert not offenders, offenders


# --- the checker itself ----------------------------------------------------------------

@pytest.mark.parametrize("rel, source", [
    ("solver/x.py", "import drivers.turntable\n"),
    ("solver/x.py", "from simulators.scene import load_scenario\n"),
    ("solver/x.py", "def f():\n    from procedures import engine\n"),
    ("solver/x.py", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import service.app\n"),
    ("solver/x.py", "import cli\n"),
    ("solver/x.py", "import importlib\nmod = importlib.import_module('drivers.camera')\n"),
    ("solver/x.py", "import typer\n"),
    ("solver/sub/x.py", "from ... import drivers\n"),
    ("drivers/turntable.py", "from procedures.engine import Step\n"),
    ("drivers/turntable.py", "import service\n"),
    ("drivers/camera.py", "from simulators import scene\n"),
    ("drivers/camera.py", "import cli.main\n"),
    ("procedures/cpc.py", "from service.app import app\n"),
    ("procedures/cpc.py", "from .. import cli\n"),
    ("procedures/cpc.py", "import simulators.scene as s\n"),
    ("service/app.py", "from cli.main import app\n"),
    ("service/app.py", "from simulators.scene import load_scenario\n"),
    ("cli/main.py", "from simulators.scene import load_scenario\n"),
    ("cli/dataset_commands.py", "__import__('simulators')\n"),
    ("scripts/tool.py", "import simulators\n"),
    ("tool.py", "from simulators import scene\n"),
])
def test_checker_detects_violations(rel, source):
    assert violations(rel, source), (rel, source)


@pytest.mark.parametrize("rel, source", [
    ("solver/x.py", "from __future__ import annotations\nimport json, hashlib\nimport numpy as np\n"
                    "import cv2\nfrom scipy.optimize import least_squares\nfrom pydantic import BaseModel\n"),
    ("solver/x.py", "from . import frames\nfrom .frames import Rx\nfrom solver.dataset import Manifest\n"),
    ("drivers/camera.py", "from solver.dataset import Frame\nimport serial\n"),
    ("simulators/render.py", "from solver.frames import Rx\nfrom simulators.scene import Scenario\n"),
    ("simulators/render.py", "from .scene import Scenario\n"),
    ("procedures/cpc.py", "from solver import planning\nfrom drivers import turntable\n"),
    ("service/app.py", "from procedures import engine\nfrom solver.dataset import ResultDocument\n"),
    ("cli/sim_commands.py", "from simulators.scene import load_scenario\n"),
    ("cli/main.py", "from cli import dataset_commands, sim_commands\n"),
    ("tests/test_x.py", "from simulators.scene import load_scenario\nimport service.app\n"),
    ("bench/speed.py", "import simulators.scene\n"),
])
def test_checker_accepts_allowed_imports(rel, source):
    assert violations(rel, source) == []


def test_checker_resolves_relative_imports():
    names = {n for n, _ in imports_of("from . import frames\nfrom ..drivers import x\n", "solver/sub/mod.py")}
    assert {"solver.sub.frames", "solver.drivers", "solver.drivers.x"} <= names
    names = {n for n, _ in imports_of("from .. import service\n", "procedures/cpc.py")}
    assert "service" in names


def test_checker_reports_unparsable_files():
    assert violations("solver/x.py", "def broken(:\n")[0].startswith("solver/x.py: cannot parse")
