"""The ``mfns`` command line: thin; each subcommand parses its arguments and calls one room."""

from __future__ import annotations

import typer

from cli import (analysis_commands, dataset_commands, intrinsics_commands, navigate_commands, plan_commands,
                 run_commands, serve_commands, sim_commands, solve_commands)

app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="MFNS calibration station (CPC method, Sensors 2017, 17, 655).")


@app.callback()
def _main() -> None:
    """MFNS calibration station (CPC method, Sensors 2017, 17, 655)."""


dataset_commands.register(app)
intrinsics_commands.register(app)
solve_commands.register(app)
run_commands.register(app)
plan_commands.register(app)
analysis_commands.register(app)
navigate_commands.register(app)
sim_commands.register(app)
serve_commands.register(app)


if __name__ == "__main__":  # pragma: no cover
    app()
