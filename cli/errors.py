"""One line per CLI error, naming the problem and the file (or the port, or the variable): no
traceback ever reaches a user.

``@one_line_errors`` wraps a subcommand: the project's own refusals (a dataset, a station file,
the settings) print ``error: <message>`` and exit 2 (the input is wrong) or 1 (the work could not
be done); a port already in use says which option changes it; anything unexpected prints its
type and message on one line and exits 1. ``typer.Exit`` / ``typer.Abort`` and Ctrl-C pass as they are.
"""

from __future__ import annotations

import errno
import functools
import socket
from typing import Any, Callable, TypeVar

import typer

F = TypeVar("F", bound=Callable[..., Any])


class PortBusy(OSError):
    """A TCP port this command would listen on is taken; the message names it and its option."""


def check_port_free(host: str, port: int, option: str) -> None:
    """PortBusy unless ``host:port`` can be listened on now (0: any free port, always fine)."""
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        try:
            s.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise PortBusy(f"port {port} on {host} is in use; choose another with {option} "
                               f"(0: any free port)") from None
            raise PortBusy(f"cannot listen on {host}:{port} ({exc.strerror}); choose another with {option}") from None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) if str(exc) else type(exc).__name__
    return text if len(text) <= 2000 else text[:2000] + " ..."


def describe(exc: BaseException) -> tuple[int, str]:
    """(exit code, the one line) for an error a subcommand let through."""
    # imported here, not at the top: the CLI's start stays light (the classes load only on an error)
    from drivers.station_file import StationFileError
    from service.settings import SettingsError
    from solver.dataset import DatasetError

    if isinstance(exc, (DatasetError, StationFileError, SettingsError, PortBusy)):
        return 2, f"error: {_one_line(exc)}"
    if isinstance(exc, RecursionError):
        return 2, "error: an input is nested too deeply to be read (a JSON or TOML file?)"
    if isinstance(exc, UnicodeDecodeError):
        return 2, f"error: an input is not UTF-8 text ({exc.reason} at byte {exc.start})"
    if isinstance(exc, OSError):
        where = f": {exc.filename}" if exc.filename else ""
        return 1, f"error: {exc.strerror or _one_line(exc)}{where}"
    return 1, f"error: {type(exc).__name__}: {_one_line(exc)}"


def one_line_errors(fn: F) -> F:
    """The subcommand ``fn`` with every error reported on one line (see the module's docstring)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:  # noqa: BLE001 - every error: one line, never a traceback
            code, line = describe(exc)
            typer.echo(line, err=True)
            raise typer.Exit(code) from None

    return wrapper  # type: ignore[return-value]
