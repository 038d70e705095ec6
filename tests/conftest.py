"""Shared fixtures: a simulated capture rendered once per test run and shared by every worker."""

from __future__ import annotations

import fcntl
import hashlib
from pathlib import Path

import pytest

from simulators.capture import write_capture
from simulators.scene import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def _code_fingerprint() -> str:
    """Changes whenever the renderer, the scenarios or the capture planner change."""
    h = hashlib.sha256()
    for pattern in ("simulators/*.py", "simulators/scenarios/*.toml", "solver/planning.py", "solver/dataset.py"):
        for p in sorted(ROOT.glob(pattern)):
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


@pytest.fixture(scope="session")
def rendered_capture(tmp_path_factory):
    """``rendered_capture(scenario, seed)`` -> path of a rendered capture folder (DATASET.md, with truth).

    Rendered once per test run: the folder lives beside pytest's per-worker temp dirs and a
    file lock makes the other xdist workers wait for it instead of rendering it again.
    """
    shared = tmp_path_factory.getbasetemp().parent / f"captures-{_code_fingerprint()}"
    shared.mkdir(exist_ok=True)

    def get(scenario: str = "paper", seed: int = 1) -> Path:
        out = shared / f"{scenario}-{seed}"
        with open(shared / f"{scenario}-{seed}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not (out / "manifest.json").exists():
                write_capture(load_scenario(scenario, seed), out, seed=seed)
        return out

    return get
