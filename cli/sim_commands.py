"""``mfns render``: the simulated station's entry point (the one place outside tests that imports simulators)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    pass
