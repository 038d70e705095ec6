"""What keeps ``mfns`` fast, checked by structure, never by a clock (timings are in bench/solver_speed.py).

- ``import cli.main`` and ``mfns --help`` load no heavy module: a subcommand's module, and with it
  OpenCV, SciPy, NumPy, FastAPI, pymodbus or harvesters, is imported only when it runs;
- the lazy listing is exactly what the modules register (names, order, help), and every command
  still resolves and parses its own options;
- parallel detection gives the serial result, bit for bit.
"""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from cli.main import COMMAND_MODULES, app, declared_commands
from solver.dataset import load_dataset
from solver.detection import detect_many

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("cv2", "scipy", "numpy", "fastapi", "uvicorn", "pymodbus", "harvesters", "serial", "pydantic",
         "solver", "drivers", "procedures", "service", "simulators")


def _heavy_modules_after(code: str) -> list[str]:
    """Top-level packages of HEAVY loaded by a fresh interpreter after running ``code``."""
    probe = (f"import sys\n{code}\n"
             f"print('MODULES=' + __import__('json').dumps(sorted({{m.split('.')[0] for m in sys.modules}})))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    loaded = json.loads(out.rsplit("MODULES=", 1)[1])
    return [m for m in HEAVY if m in loaded]


def test_importing_the_cli_loads_no_heavy_module():
    assert _heavy_modules_after("import cli.main") == []


def test_help_loads_no_heavy_module_and_lists_every_command():
    code = ("from cli.main import app\ntry:\n    app(['--help'], prog_name='mfns')\nexcept SystemExit as e:\n"
            "    assert e.code == 0, e.code")
    assert _heavy_modules_after(code) == []


def test_a_subcommand_loads_what_it_needs_and_no_more():
    """``mfns validate`` needs the dataset models, not OpenCV's detectors or the web service."""
    code = ("from cli.main import app\ntry:\n    app(['validate', '--help'], prog_name='mfns')\n"
            "except SystemExit as e:\n    assert e.code == 0, e.code")
    loaded = _heavy_modules_after(code)
    assert "pydantic" in loaded and "solver" in loaded
    assert not {"fastapi", "uvicorn", "pymodbus", "harvesters", "simulators", "service"} & set(loaded)


def _eager_app() -> typer.Typer:
    """The app as it was before the lazy listing: every module imported and registered."""
    eager = typer.Typer(no_args_is_help=True, add_completion=False,
                        help="MFNS calibration station (CPC method, Sensors 2017, 17, 655).")

    @eager.callback()
    def _main() -> None:
        """MFNS calibration station (CPC method, Sensors 2017, 17, 655)."""

    for module in COMMAND_MODULES:
        importlib.import_module(f"cli.{module}").register(eager)
    return eager


def test_the_lazy_listing_is_what_the_modules_register():
    eager = typer.main.get_group(_eager_app())
    assert list(declared_commands()) == list(eager.commands)
    for name, command in eager.commands.items():
        assert declared_commands()[name][1] == command.help, name
    runner = CliRunner()
    lazy_help = runner.invoke(app, ["--help"], prog_name="mfns")
    eager_help = runner.invoke(_eager_app(), ["--help"], prog_name="mfns")
    assert lazy_help.exit_code == 0 and lazy_help.output == eager_help.output


@pytest.mark.parametrize("name", list(declared_commands()))
def test_every_command_resolves_with_its_own_options(name):
    runner = CliRunner()
    lazy = runner.invoke(app, [name, "--help"], prog_name="mfns")
    eager = runner.invoke(_eager_app(), [name, "--help"], prog_name="mfns")
    assert lazy.exit_code == 0, lazy.output
    assert lazy.output == eager.output


def test_a_mistyped_command_is_refused_with_a_suggestion():
    result = CliRunner().invoke(app, ["slove"], prog_name="mfns")
    assert result.exit_code == 2 and "No such command" in result.output and "solve" in result.output


def test_parallel_detection_equals_serial(rendered_capture):
    """Threads (OpenCV releases the GIL in findChessboardCorners and cornerSubPix) change nothing:
    the same corners to the last bit and the same verdicts, in the same order."""
    ds = load_dataset(rendered_capture("paper", 1))
    frames = ds.manifest.frames[::4]
    sources = [(f.id, (lambda f=f: ds.load_image(f))) for f in frames]
    serial = detect_many(sources, ds.manifest.board, workers=1)
    parallel = detect_many(sources, ds.manifest.board, workers=4)
    assert list(serial) == list(parallel) == [f.id for f in frames]
    for fid, s in serial.items():
        p = parallel[fid]
        assert s.ok and p.ok and s.reason == p.reason and s.sharpness == p.sharpness
        assert np.array_equal(s.image_points, p.image_points) and np.array_equal(s.ids, p.ids)


def test_a_joint_solve_loads_no_scipy(tmp_path):
    """SciPy costs start-up (its sparse and spatial modules); the solve path needs neither: the exact
    Jacobian and the per-frame normal equations are NumPy, and so is the rotation log map. The
    corners are simulated here (the simulators use SciPy) and solved in a fresh interpreter."""
    import pickle

    from simulators.capture import simulated_corners
    from simulators.scene import load_scenario

    manifest, observations = simulated_corners(load_scenario("paper"), 3)
    problem = tmp_path / "problem.pickle"
    problem.write_bytes(pickle.dumps((observations, {c.id: (c.width, c.height) for c in manifest.cameras},
                                      manifest.gauge, manifest.turntable.kinematics)))
    code = ("import pickle\nfrom solver.calibrate import calibrate_joint\n"
            f"obs, sizes, gauge, kinematics = pickle.loads(open({str(problem)!r}, 'rb').read())\n"
            "result, solution = calibrate_joint(obs, sizes, gauge, kinematics=kinematics)\n"
            "assert solution.covariance.shape == (solution.layout.size, solution.layout.size)\n"
            "assert abs(solution.sigma_px - 0.1) < 0.01, solution.sigma_px")
    loaded = _heavy_modules_after(code)
    assert "solver" in loaded and "scipy" not in loaded


def test_observed_mask_agrees_with_opencv_point_in_polygon():
    """The covariance sidecar's observed area (solver/uncertainty.py), vectorised: the same verdict as
    cv2.pointPolygonTest on the boards' convex hulls, point for point, including grid points on an
    outline."""
    import cv2

    from solver.uncertainty import observed_mask

    rng = np.random.default_rng(0)
    square = np.array([[100.0, 100.0], [300.0, 100.0], [300.0, 300.0], [100.0, 300.0]])
    hulls = [rng.uniform(0, 1280, (int(rng.integers(3, 90)), 2)) for _ in range(50)] + [square]
    points = np.r_[rng.uniform(-100, 1400, (400, 2)), [[100.0, 200.0], [300.0, 300.0], [200.0, 99.0]]]
    for pts in hulls:
        hull = cv2.convexHull(pts.astype(np.float32).reshape(-1, 1, 2))
        want = np.array([cv2.pointPolygonTest(hull, (float(u), float(v)), False) >= 0 for u, v in points])
        assert np.array_equal(observed_mask(points, [pts]), want)


def test_running_a_command_parses_no_source():
    """``mfns solve --help`` (and so ``mfns solve``) finds its module by the register lines alone: the
    ``ast`` parse of every command module (what ``mfns --help`` needs for the listing) is not run."""
    code = ("import cli.main\ntry:\n    cli.main.app(['solve', '--help'], prog_name='mfns')\nexcept SystemExit as e:\n"
            "    assert e.code == 0, e.code\nprint('PARSED=%d' % cli.main.declared_commands.cache_info().misses)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert "PARSED=0" in out


def test_the_register_lines_name_what_the_parse_finds():
    from cli.main import command_modules

    assert command_modules() == {name: module for name, (module, _) in declared_commands().items()}


def test_prefetched_frames_are_the_frames_read_in_place(rendered_capture):
    """``mfns solve`` decodes frames ahead while it imports the solver (solver/image_prefetch.py):
    every frame comes out of the prefetch, bit for bit what ``load_image`` decodes itself, and no
    more than ``ahead`` frames are held at any time."""
    from solver.image_prefetch import ImagePrefetch

    folder = rendered_capture("paper", 1)
    plain = load_dataset(folder)
    with ImagePrefetch.for_folder(folder, ahead=5) as prefetch:
        ds = load_dataset(folder, prefetch=prefetch)
        taken, frames = 0, ds.manifest.frames[:12]
        for frame in frames:
            assert len(prefetch._pending) <= 5
            taken += prefetch._pending.get(ds.image_path(frame).absolute()) is not None
            assert np.array_equal(ds.load_image(frame), plain.load_image(frame)), frame.id
        assert taken == len(frames)
        assert prefetch.take(ds.image_path(ds.manifest.frames[0])) is None   # handed over once only


def test_prefetched_bytes_are_checked_as_the_loaders_own(rendered_capture, tmp_path):
    """The prefetch trusts nothing: a frame whose file was swapped for another valid PNG (wrong sha256)
    or for an image of another size is refused by ``load_image`` with the same message as without
    the prefetch (the size checked with the hash check off), and a manifest entry pointing outside the folder is never read by it."""
    import shutil

    from solver.dataset import DatasetError
    from solver.image_prefetch import ImagePrefetch

    folder = tmp_path / "capture"
    shutil.copytree(rendered_capture("paper", 1), folder)
    frames = load_dataset(folder).manifest.frames
    swapped, resized = frames[0], frames[1]
    (folder / swapped.file).write_bytes((folder / frames[2].file).read_bytes())
    import cv2
    (folder / resized.file).write_bytes(cv2.imencode(".png", np.zeros((64, 80), np.uint8))[1].tobytes())
    messages = {}
    for label, prefetch in (("plain", None), ("prefetch", ImagePrefetch.for_folder(folder))):
        ds = load_dataset(folder, prefetch=prefetch)
        for frame, verify in ((swapped, True), (resized, False)):
            with pytest.raises(DatasetError) as err:
                ds.load_image(frame, verify_hash=verify)
            messages.setdefault(frame.id, set()).add(str(err.value))
        assert np.array_equal(ds.load_image(frames[3]), load_dataset(rendered_capture("paper", 1)).load_image(frames[3]))
        if prefetch is not None:
            prefetch.close()
    assert all(len(m) == 1 for m in messages.values()), messages
    assert "sha256" in next(iter(messages[swapped.id])) and "80 x 64" in next(iter(messages[resized.id]))

    (tmp_path / "outside.png").write_bytes((folder / frames[3].file).read_bytes())
    w, h = load_dataset(folder).manifest.cameras[0].width, load_dataset(folder).manifest.cameras[0].height
    with ImagePrefetch(folder, ["../outside.png"], {"../outside.png": (w, h)}) as outside:
        assert outside.take(tmp_path / "outside.png") is None


def _imports_inside(function) -> list[str]:  # noqa: ANN001
    """Modules a function imports in its body (``import x`` and ``from x import y``), read from its source."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(function)))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.append(node.module)
        elif isinstance(node, ast.Import):
            out += [a.name for a in node.names]
    return out


def test_the_solve_command_loads_no_service_device_or_scipy_module():
    """What ``mfns solve`` imports (its module, then what its function imports when it runs): the
    solver, pydantic, NumPy and OpenCV, none of the web service, the device drivers, the simulators
    or SciPy."""
    from cli.solve_commands import solve

    modules = _imports_inside(solve.__wrapped__ if hasattr(solve, "__wrapped__") else solve)
    assert "solver.image_prefetch" in modules and "solver.pipeline" in modules
    loaded = _heavy_modules_after("import cli.solve_commands\n" + "\n".join(f"import {m}" for m in modules))
    assert {"solver", "pydantic", "numpy", "cv2"} <= set(loaded)
    assert not {"fastapi", "uvicorn", "pymodbus", "harvesters", "serial", "scipy", "service", "drivers",
                "procedures", "simulators"} & set(loaded), loaded


def test_the_prefetch_loads_neither_pydantic_nor_the_solver():
    """The prefetch starts before pydantic and the solver are imported, so that their import overlaps
    the decoding: it must not pull them in itself."""
    loaded = _heavy_modules_after("import solver.image_prefetch")
    assert set(loaded) == {"cv2", "numpy", "solver"}
    code = "import solver.image_prefetch, sys\nprint('SOLVER=' + ','.join(sorted(m for m in sys.modules if m.startswith('solver'))))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert out.split("SOLVER=")[1].split() == ["solver,solver.image_prefetch"]
