"""The ``mfns`` command line: thin; each subcommand parses its arguments and calls one room.

Start-up is kept short by importing a subcommand's module (and with it OpenCV, SciPy, FastAPI,
pymodbus, ...) only when that subcommand runs: ``mfns --help`` lists the commands from the
modules' source (their ``register`` functions and the commands' docstrings, read with ``ast``)
without importing them. Running a command parses no source at all: its module is found by a
regular expression over the ``register`` lines (parsing the eleven modules with ``ast`` cost
212 M instructions, about an eighth of ``mfns solve``'s start-up, measured with cachegrind).
"""

from __future__ import annotations

import ast
import importlib
import os
import re
from functools import lru_cache
from pathlib import Path

# The solver's dense matrices are a few hundred wide: OpenBLAS threads buy nothing there and, on
# a machine whose cores are busy, spin: eigh of a 300 x 300 matrix measured 25-50 ms on one
# thread and 180-900 ms on two at load 9. Set before NumPy loads; the user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import typer  # noqa: E402
from typer.core import TyperCommand, TyperGroup  # noqa: E402

COMMAND_MODULES = ("dataset_commands", "intrinsics_commands", "solve_commands", "run_commands",
                   "plan_commands", "analysis_commands", "navigate_commands", "sim_commands", "serve_commands",
                   "doctor_commands", "cameras_commands")
"""The modules of ``cli/`` whose ``register(app)`` adds subcommands, in the order of ``mfns --help``."""

HELP = "MFNS calibration station (CPC method, Sensors 2017, 17, 655)."


def _registered_in(source: str) -> list[tuple[str, str]]:
    """(command name, function name) of every ``app.command("name")(function)`` in ``register``."""
    tree = ast.parse(source)
    out = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name == "register":
            for call in ast.walk(node):
                if (isinstance(call, ast.Call) and isinstance(call.func, ast.Call)
                        and isinstance(call.func.func, ast.Attribute) and call.func.func.attr == "command"
                        and call.func.args and isinstance(call.func.args[0], ast.Constant)
                        and call.args and isinstance(call.args[0], ast.Name)):
                    out.append((call.func.args[0].value, call.args[0].id))
    return out


_REGISTER_LINE = re.compile(r"""app\.command\(\s*["']([^"']+)["']\s*\)\s*\(\s*\w+\s*\)""")


@lru_cache(maxsize=1)
def command_modules() -> dict[str, str]:
    """{command name: module} from the ``app.command("name")(function)`` lines of the modules' source,
    by a regular expression (no parse, nothing imported): what running one command needs."""
    here = Path(__file__).resolve().parent
    return {name: module for module in COMMAND_MODULES
            for name in _REGISTER_LINE.findall((here / f"{module}.py").read_text(encoding="utf-8"))}


@lru_cache(maxsize=1)
def declared_commands() -> dict[str, tuple[str, str | None]]:
    """{command name: (module, the command function's docstring)}, read from source, nothing imported."""
    here = Path(__file__).resolve().parent
    commands: dict[str, tuple[str, str | None]] = {}
    for module in COMMAND_MODULES:
        source = (here / f"{module}.py").read_text(encoding="utf-8")
        tree = ast.parse(source)
        docs = {n.name: ast.get_docstring(n) for n in tree.body if isinstance(n, ast.FunctionDef)}
        for name, function in _registered_in(source):
            commands[name] = (module, docs.get(function))
    return commands


def load_command(name: str) -> typer.core.click.Command:
    """The real command: its module imported and registered on a scratch app."""
    module = importlib.import_module(f"cli.{command_modules()[name]}")
    scratch = typer.Typer(add_completion=False)
    module.register(scratch)

    @scratch.callback()
    def _group() -> None:  # a group even for a module with one command
        """scratch"""

    return typer.main.get_group(scratch).commands[name]


class _Placeholders(dict):
    """The group's command table: placeholders (name and help only), read from source on first look."""

    _filled = False

    def _fill(self) -> None:
        if not self._filled:
            self._filled = True
            for name, (_, doc) in declared_commands().items():
                super().__setitem__(name, TyperCommand(name=name, help=doc, callback=None))

    def __getitem__(self, key):  # noqa: ANN001, ANN204
        self._fill()
        return super().__getitem__(key)

    def __iter__(self):  # noqa: ANN204
        self._fill()
        return super().__iter__()

    def __len__(self) -> int:
        self._fill()
        return super().__len__()

    def __contains__(self, key) -> bool:  # noqa: ANN001
        self._fill()
        return super().__contains__(key)

    def get(self, key, default=None):  # noqa: ANN001, ANN201
        self._fill()
        return super().get(key, default)

    def keys(self):  # noqa: ANN201
        self._fill()
        return super().keys()

    def items(self):  # noqa: ANN201
        self._fill()
        return super().items()

    def values(self):  # noqa: ANN201
        self._fill()
        return super().values()


class LazyCommands(TyperGroup):
    """A group that lists placeholders (name and help only) and loads a command when it is invoked."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
        super().__init__(*args, **kwargs)
        self.commands = _Placeholders()

    def resolve_command(self, ctx, args):  # noqa: ANN001, ANN201
        if args and args[0] in command_modules():
            return args[0], load_command(args[0]), args[1:]
        return super().resolve_command(ctx, args)


app = typer.Typer(cls=LazyCommands, no_args_is_help=True, add_completion=False, help=HELP)


@app.callback()
def _main() -> None:
    """MFNS calibration station (CPC method, Sensors 2017, 17, 655)."""


if __name__ == "__main__":  # pragma: no cover
    app()
