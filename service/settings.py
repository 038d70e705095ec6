"""The service's configuration: where the runs live, which stations it drives, who may do what.

Read from a TOML file (``mfns serve --config FILE``) and from the environment (``MFNS_*``,
which wins). Every key has a default that works out of the box: SQLite and run folders under
``./var/``, CORS closed, tokens generated at start when none are configured.

Example file::

    db = "var/runs.sqlite"
    runs_root = "var/runs"
    stations = ["stations/lab-a.toml"]
    cors_origins = []

    [[tokens]]
    name = "anna"
    role = "technician"
    token = "..."          # at least 16 characters
"""

from __future__ import annotations

import secrets
import tomllib
from enum import Enum
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict
from pydantic_settings import SettingsError as EnvironmentParseError


class Role(str, Enum):
    """What a token may do. Each role may do what the ones before it may (viewer < ... < admin)."""

    viewer = "viewer"  # read runs, results, devices, events
    technician = "technician"  # + start, pause, resume, abort runs; answer operator steps; jog; preview
    scheduler = "scheduler"  # + schedule runs for a time, reorder the queue
    admin = "admin"  # everything

    @property
    def rank(self) -> int:
        return list(Role).index(self)


class Token(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=64, description="who holds it; recorded as 'requested by'")
    role: Role
    token: str = Field(min_length=16, max_length=256, repr=False)


class ServiceSettings(BaseSettings):
    """``MFNS_DB``, ``MFNS_RUNS_ROOT``, ``MFNS_STATIONS`` (JSON list), ``MFNS_TOKENS`` (JSON list of
    {name, role, token}), ``MFNS_CORS_ORIGINS`` (JSON list)."""

    model_config = SettingsConfigDict(env_prefix="MFNS_", extra="forbid")

    db: Path = Path("var/runs.sqlite")
    runs_root: Path = Path("var/runs")
    stations: list[Path] = Field(default_factory=list, description="station files (HARDWARE.md)")
    tokens: list[Token] = Field(default_factory=list)
    cors_origins: list[str] = Field(default_factory=list, description="origins allowed to call the API from a browser")
    max_body_bytes: int = Field(default=1_000_000, gt=0, description="largest request body accepted")
    max_upload_bytes: int = Field(default=2_000_000_000, gt=0, description="largest capture folder zip accepted")
    device_timeout_s: float = Field(default=30.0, gt=0, description="longest an API call waits on a device")

    @field_validator("tokens")
    @classmethod
    def _unique(cls, tokens: list[Token]) -> list[Token]:
        seen: set[str] = set()
        for t in tokens:
            if t.token in seen:
                raise ValueError(f"token of {t.name!r} is also another's: every token must be different")
            seen.add(t.token)
        return tokens


class SettingsError(ValueError):
    """A bad configuration; the message names the file and the key."""


def load_settings(path: Path | None = None, **overrides: object) -> ServiceSettings:
    """Settings from ``path`` (TOML, optional), then the environment, then ``overrides``."""
    data: dict = {}
    if path is not None:
        try:
            data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise SettingsError(f"{path}: {exc}") from None

    class _EnvOverFile(ServiceSettings):
        @classmethod
        def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                       file_secret_settings):  # noqa: ANN001, ANN206
            return env_settings, init_settings

    try:
        merged = _EnvOverFile(**data)  # the environment over the file
    except EnvironmentParseError as exc:  # e.g. MFNS_TOKENS='not json'
        field = str(exc).split('field "', 1)[-1].split('"', 1)[0] if 'field "' in str(exc) else ""
        name = f"MFNS_{field.upper()}" if field else "an MFNS_* variable"
        raise SettingsError(f"environment: {name} is not valid JSON (MFNS_TOKENS, MFNS_STATIONS and "
                            "MFNS_CORS_ORIGINS are JSON lists)") from None
    except ValidationError as exc:
        where = f"{path}: " if path else ""
        first = exc.errors()[0]
        key = ".".join(str(p) for p in first["loc"])
        raise SettingsError(f"{where}{key}: {first['msg']}") from None
    try:
        given = {k: v for k, v in overrides.items() if v is not None}
        return ServiceSettings(**{**merged.model_dump(), **given})  # the command line over both
    except ValidationError as exc:
        where = f"{path}: " if path else ""
        first = exc.errors()[0]
        key = ".".join(str(p) for p in first["loc"])
        raise SettingsError(f"{where}{key}: {first['msg']}") from None


def generated_tokens() -> list[Token]:
    """A technician and an admin token for a service started without any configured."""
    return [Token(name="technician", role=Role.technician, token=secrets.token_urlsafe(24)),
            Token(name="admin", role=Role.admin, token=secrets.token_urlsafe(24))]
