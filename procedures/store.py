"""The run store: runs, their steps, frames and events, persisted as they happen.

The engine writes every state change, step, frame and event here before it goes on, so a
crash (power cut, SIGKILL) loses nothing that was reported done; the service reads the same
store from its own threads (or processes) to list, queue and stream runs.

``SqliteRunStore`` keeps it in one SQLite file: WAL mode (readers never block the writer),
``synchronous=FULL`` (a committed call survives a power cut), foreign keys, a busy timeout,
a bounded pool of connections (each transaction borrows one and gives it back, so threads
that come and go, like a web server's, leave nothing open), and a ``schema_version`` table with forward-only migrations so a
newer store opens a file written by an older one.

Conventions: every call is one transaction; JSON is stored as text; times are UTC and
written as ISO 8601 (``2026-12-12T08:00:00.000000+00:00``); a naive ``datetime`` given to the
store is taken as UTC. Angles in degrees.
"""

from __future__ import annotations

import json
import logging
import os
import sqlite3
import threading
import time as _time_module
import uuid
from abc import ABC, abstractmethod
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from enum import Enum
from pathlib import Path, PurePosixPath
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

log = logging.getLogger(__name__)

__all__ = [
    "ALLOWED", "TERMINAL", "ACTIVE", "RunState", "StepState", "RunRecord", "StepRecord", "FrameRecord",
    "EventRecord", "RunStore", "SqliteRunStore", "StoreError", "TransitionError", "RunNotFound",
    "DuplicateFrame", "SCHEMA_VERSION", "utcnow", "dumps",
]


# --- states ------------------------------------------------------------------------------

class RunState(str, Enum):
    queued = "queued"
    running = "running"
    paused = "paused"
    waiting_for_operator = "waiting_for_operator"
    aborting = "aborting"
    aborted = "aborted"
    failed = "failed"
    done = "done"
    interrupted = "interrupted"


_S = RunState
#: The allowed transitions. ``aborting -> interrupted`` is there because a crash can happen
#: while aborting (``mark_interrupted`` covers aborting runs); an interrupted run is then
#: resumed (and aborts again at its first checkpoint if asked) or aborted directly.
ALLOWED: dict[RunState, set[RunState]] = {
    _S.queued: {_S.running, _S.aborted},
    _S.running: {_S.paused, _S.waiting_for_operator, _S.aborting, _S.failed, _S.done, _S.interrupted},
    _S.paused: {_S.running, _S.aborting, _S.interrupted},
    _S.waiting_for_operator: {_S.running, _S.paused, _S.aborting, _S.interrupted},
    _S.aborting: {_S.aborted, _S.failed, _S.interrupted},
    _S.interrupted: {_S.running, _S.aborted},
    _S.aborted: set(),
    _S.failed: set(),
    _S.done: set(),
}
#: States a run never leaves.
TERMINAL: frozenset[RunState] = frozenset({_S.aborted, _S.failed, _S.done})
#: States of a run an engine is executing; after a crash these become ``interrupted``.
ACTIVE: frozenset[RunState] = frozenset({_S.running, _S.paused, _S.waiting_for_operator, _S.aborting})

StepState = Literal["running", "done", "failed", "skipped"]


# --- errors ------------------------------------------------------------------------------

class StoreError(Exception):
    """The store cannot do what was asked (e.g. a file written by a newer version)."""


class TransitionError(StoreError):
    """A state change that ALLOWED does not permit."""

    def __init__(self, run_id: str, current: RunState, wanted: RunState) -> None:
        self.run_id, self.current, self.wanted = run_id, current, wanted
        super().__init__(f"run {run_id}: {current.value} -> {wanted.value} is not allowed")


class RunNotFound(StoreError, KeyError):
    """No run with that id."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else "run not found"


class DuplicateFrame(StoreError):
    """A frame id already recorded for that run; the store is unchanged."""


# --- records -----------------------------------------------------------------------------

def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def _utc(t: datetime) -> datetime:
    """``t`` in UTC; ValueError (never OverflowError) for a time that falls outside years 1..9999 there."""
    try:
        return t.replace(tzinfo=timezone.utc) if t.tzinfo is None else t.astimezone(timezone.utc)
    except OverflowError:
        raise ValueError(f"{t.isoformat()} is outside years 1..9999 once converted to UTC") from None


def _iso(t: datetime) -> str:
    return _utc(t).isoformat(timespec="microseconds")


def _time(text: str | None) -> datetime | None:
    return None if text is None else datetime.fromisoformat(text)


def _json_default(value: Any) -> Any:
    """numpy scalars and arrays (``item``/``tolist``), datetimes, paths, enums and sets."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, datetime):
        return _iso(value)
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, (PurePosixPath, Path)):
        return str(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    raise TypeError(f"{type(value).__name__} is not JSON-able")


def dumps(value: Any) -> str:
    """JSON text as the store writes it (raises TypeError for what JSON cannot hold)."""
    return json.dumps(value, default=_json_default, separators=(",", ":"))


class _Record(BaseModel):
    model_config = ConfigDict(frozen=True)


class RunRecord(_Record):
    id: str
    state: RunState
    config: dict[str, Any]
    station: str
    requested_by: str
    created: datetime
    updated: datetime
    scheduled_for: datetime | None = None
    message: str | None = None
    #: 1-based place among the station's queued runs (creation order unless reordered); None unless queued.
    queue_position: int | None = None


class StepRecord(_Record):
    name: str
    state: StepState
    outputs: dict[str, Any] = Field(default_factory=dict)
    started: datetime | None = None
    finished: datetime | None = None
    message: str | None = None
    #: how many times the step was started (re-runs after a pause or a crash count)
    attempts: int = 0


class FrameRecord(_Record):
    """One recorded image. ``file`` is relative to the run folder (POSIX, no ``..``)."""

    frame_id: str
    camera: str
    kind: str  # 'turntable' | 'free' | 'laser' | ...
    file: str
    sha256: str
    #: turntable readings at the exposure, degrees; a 'turntable' frame must carry the main one
    reading_main_deg: float | None = None
    reading_aux_deg: float | None = None
    extra: dict[str, Any] = Field(default_factory=dict)
    recorded_at: datetime = Field(default_factory=utcnow)

    @field_validator("file")
    @classmethod
    def _relative(cls, v: str) -> str:
        p = PurePosixPath(v)
        if not v or p.is_absolute() or ".." in p.parts or "\\" in v:
            raise ValueError(f"file must be a relative path inside the run folder, not {v!r}")
        return v

    @field_validator("sha256")
    @classmethod
    def _hex(cls, v: str) -> str:
        v = v.lower()
        if len(v) != 64 or any(c not in "0123456789abcdef" for c in v):
            raise ValueError("sha256 must be 64 hex digits")
        return v

    @model_validator(mode="after")
    def _turntable_reading(self) -> "FrameRecord":
        if self.kind == "turntable" and self.reading_main_deg is None:
            raise ValueError("a turntable frame needs reading_main_deg")
        return self


class EventRecord(_Record):
    run_id: str
    #: per-run, 1, 2, 3, ...; 0 only on the engine's synthetic 'lagged' marker
    seq: int
    time: datetime
    type: str
    payload: dict[str, Any] = Field(default_factory=dict)


# --- the interface -----------------------------------------------------------------------

class RunStore(ABC):
    """Where runs live. Every method is one atomic transaction and safe to call from any thread."""

    # runs
    @abstractmethod
    def create_run(self, config: dict, *, station: str, requested_by: str,
                   scheduled_for: datetime | None = None) -> str: ...
    @abstractmethod
    def get_run(self, run_id: str) -> RunRecord: ...
    @abstractmethod
    def list_runs(self, *, state: RunState | str | None = None, station: str | None = None,
                  limit: int = 100) -> list[RunRecord]: ...
    @abstractmethod
    def set_state(self, run_id: str, state: RunState | str, message: str | None = None) -> RunRecord: ...
    @abstractmethod
    def mark_interrupted(self, *, station: str | None = None) -> list[str]: ...
    @abstractmethod
    def next_queued(self, station: str, now: datetime | None = None) -> RunRecord | None: ...
    @abstractmethod
    def reorder_queue(self, station: str, order: list[str]) -> list[RunRecord]: ...

    # steps
    @abstractmethod
    def start_step(self, run_id: str, name: str) -> None: ...
    @abstractmethod
    def finish_step(self, run_id: str, name: str, outputs: dict) -> None: ...
    @abstractmethod
    def fail_step(self, run_id: str, name: str, message: str) -> None: ...
    @abstractmethod
    def skip_step(self, run_id: str, name: str, message: str | None = None) -> None: ...
    @abstractmethod
    def steps(self, run_id: str) -> list[StepRecord]: ...
    @abstractmethod
    def step_outputs(self, run_id: str) -> dict[str, dict]: ...

    # frames
    @abstractmethod
    def add_frame(self, run_id: str, frame: FrameRecord) -> None: ...
    @abstractmethod
    def frames(self, run_id: str) -> list[FrameRecord]: ...

    # events
    @abstractmethod
    def append_event(self, run_id: str, type: str, payload: dict, *, time: datetime | None = None) -> int: ...
    @abstractmethod
    def events(self, run_id: str, after: int = 0, limit: int = 1000) -> list[EventRecord]: ...

    def close(self) -> None:  # noqa: B027 - optional
        """Release what the store holds (connections); the default holds nothing."""


# --- SQLite ------------------------------------------------------------------------------

#: Migrations, one script per version: never edit a released one, append a new one.
MIGRATIONS: dict[int, str] = {
    1: """
        CREATE TABLE runs (
            n INTEGER PRIMARY KEY,
            id TEXT NOT NULL UNIQUE,
            state TEXT NOT NULL,
            config TEXT NOT NULL,
            station TEXT NOT NULL,
            requested_by TEXT NOT NULL,
            created TEXT NOT NULL,
            updated TEXT NOT NULL,
            message TEXT
        );
        CREATE TABLE steps (
            n INTEGER PRIMARY KEY,
            run_id TEXT NOT NULL REFERENCES runs(id) ON DELETE CASCADE,
            name TEXT NOT NULL,
            state TEXT NOT NULL,
            outputs TEXT NOT NULL DEFAULT '{}',
            started TEXT,
            finished TEXT,
            message TEXT,
            UNIQUE (run_id, name)
        );
        CREATE TABLE frames (
            n INTEGER PRIMARY KEY,
            run_id TEXT NOT NULL REFERENCES runs(id) ON DELETE CASCADE,
            frame_id TEXT NOT NULL,
            camera TEXT NOT NULL,
            kind TEXT NOT NULL,
            file TEXT NOT NULL,
            sha256 TEXT NOT NULL,
            reading_main_deg REAL,
            reading_aux_deg REAL,
            extra TEXT NOT NULL DEFAULT '{}',
            recorded_at TEXT NOT NULL,
            UNIQUE (run_id, frame_id)
        );
        CREATE TABLE events (
            run_id TEXT NOT NULL REFERENCES runs(id) ON DELETE CASCADE,
            seq INTEGER NOT NULL,
            time TEXT NOT NULL,
            type TEXT NOT NULL,
            payload TEXT NOT NULL DEFAULT '{}',
            PRIMARY KEY (run_id, seq)
        ) WITHOUT ROWID;
    """,
    2: """
        ALTER TABLE runs ADD COLUMN scheduled_for TEXT;
        ALTER TABLE steps ADD COLUMN attempts INTEGER NOT NULL DEFAULT 0;
        UPDATE steps SET attempts = 1 WHERE started IS NOT NULL;
        CREATE INDEX runs_station_state ON runs (station, state, created);
    """,
    3: """
        ALTER TABLE runs ADD COLUMN queue_rank REAL;
        UPDATE runs SET queue_rank = n;
    """,
}
SCHEMA_VERSION = max(MIGRATIONS)

_RUN_COLUMNS = """
    r.id, r.state, r.config, r.station, r.requested_by, r.created, r.updated, r.scheduled_for, r.message,
    CASE WHEN r.state = 'queued' THEN (
        SELECT COUNT(*) FROM runs q WHERE q.state = 'queued' AND q.station = r.station
          AND (q.queue_rank < r.queue_rank OR (q.queue_rank = r.queue_rank AND q.n <= r.n))
    ) END AS queue_position
"""


class SqliteRunStore(RunStore):
    """The run store in one SQLite file, usable from many threads and processes at once."""

    #: most connections open at once; a transaction that finds them all busy waits for one
    MAX_CONNECTIONS = 8
    #: connections kept open between transactions; more are closed as they come back, so a
    #: burst's connections (2 file descriptors each: the database and its WAL) do not outlive it
    MAX_IDLE = 2

    def __init__(self, path: str | Path, *, busy_timeout_ms: int = 10_000,
                 max_connections: int = MAX_CONNECTIONS) -> None:
        if max_connections < 1:
            raise ValueError("max_connections must be at least 1")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._busy_timeout_ms = busy_timeout_ms
        self._max = max_connections
        self._idle: list[sqlite3.Connection] = []  # open, not lent out
        self._open = 0  # lent out + idle
        self._cond = threading.Condition()
        self._closed = False
        self._pid = os.getpid()
        self._migrate()

    # connections and transactions

    def _new_connection(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False,
                               timeout=self._busy_timeout_ms / 1000)
        try:
            conn.row_factory = sqlite3.Row
            conn.execute(f"PRAGMA busy_timeout = {int(self._busy_timeout_ms)}")
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if mode.lower() != "wal":
                log.warning("%s: journal_mode is %s, not WAL", self.path, mode)
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA foreign_keys = ON")
        except BaseException:
            conn.close()
            raise
        return conn

    def _acquire(self) -> sqlite3.Connection:
        """A connection for one transaction: an idle one, a new one while fewer than
        ``max_connections`` are open, else the next one given back (at most the busy timeout,
        then ``sqlite3.OperationalError`` "database is busy", which the service answers 503)."""
        with self._cond:
            if self._pid != os.getpid():  # forked: the parent's connections must not be used here
                self._pid, self._idle, self._open = os.getpid(), [], 0
            deadline = _time_module.monotonic() + self._busy_timeout_ms / 1000
            while True:
                if self._closed:
                    raise StoreError(f"{self.path}: store is closed")
                if self._idle:
                    return self._idle.pop()
                if self._open < self._max:
                    self._open += 1
                    break
                left = deadline - _time_module.monotonic()
                if left <= 0:
                    raise sqlite3.OperationalError(f"database is busy: all {self._max} connections to "
                                                   f"{self.path} are in use")
                self._cond.wait(left)
        try:
            return self._new_connection()
        except BaseException:
            with self._cond:
                self._open -= 1
                self._cond.notify()
            raise

    def _release(self, conn: sqlite3.Connection, *, broken: bool = False) -> None:
        with self._cond:
            if self._closed or broken or conn.in_transaction or len(self._idle) >= self.MAX_IDLE:
                self._open -= 1
                conn.close()
            else:
                self._idle.append(conn)
            self._cond.notify()

    @contextmanager
    def _connection(self) -> Iterator[sqlite3.Connection]:
        conn = self._acquire()
        broken = False
        try:
            yield conn
        except sqlite3.OperationalError:
            broken = True  # a connection in doubt (I/O, busy) is not lent again
            raise
        finally:
            self._release(conn, broken=broken)

    def connection_count(self) -> int:
        """How many connections are open now (lent out or idle): at most ``max_connections``."""
        with self._cond:
            return self._open

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction; BEGIN IMMEDIATE takes the write lock up front (no upgrade deadlocks)."""
        with self._connection() as conn:
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
                conn.execute("COMMIT")
            except BaseException:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                raise

    @contextmanager
    def _read(self) -> Iterator[sqlite3.Connection]:
        """One read transaction: every statement in it sees the same snapshot."""
        with self._connection() as conn:
            conn.execute("BEGIN")
            try:
                yield conn
            finally:
                if conn.in_transaction:
                    conn.execute("COMMIT")

    def close(self) -> None:
        """Close every idle connection now and each lent one when it is given back; the store
        cannot be used afterwards."""
        with self._cond:
            self._closed = True
            conns, self._idle = self._idle, []
            self._open -= len(conns)
            self._cond.notify_all()
        for conn in conns:
            try:
                conn.close()
            except sqlite3.Error:  # pragma: no cover - best effort
                log.exception("closing %s", self.path)

    def __enter__(self) -> "SqliteRunStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # schema

    def schema_version(self) -> int:
        with self._read() as c:
            return _read_version(c)

    def _migrate(self) -> None:
        with self._write() as c:
            c.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL)")
            version = _read_version(c)
            if version > SCHEMA_VERSION:
                raise StoreError(f"{self.path}: schema version {version} is newer than this software "
                                 f"understands ({SCHEMA_VERSION}); upgrade the software")
            for v in range(version + 1, SCHEMA_VERSION + 1):
                for statement in _statements(MIGRATIONS[v]):
                    c.execute(statement)
                log.info("%s: schema migrated to version %d", self.path, v)
            if version != SCHEMA_VERSION:
                c.execute("DELETE FROM schema_version")
                c.execute("INSERT INTO schema_version (version) VALUES (?)", (SCHEMA_VERSION,))

    # runs

    def create_run(self, config: dict, *, station: str, requested_by: str,
                   scheduled_for: datetime | None = None) -> str:
        now = utcnow()
        # sortable: creation time first, then randomness
        run_id = f"{now.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:12]}"
        with self._write() as c:
            c.execute(
                "INSERT INTO runs (id, state, config, station, requested_by, created, updated, scheduled_for)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (run_id, RunState.queued.value, dumps(config), station, requested_by, _iso(now), _iso(now),
                 None if scheduled_for is None else _iso(scheduled_for)))
            c.execute("UPDATE runs SET queue_rank = n WHERE id = ?", (run_id,))
        return run_id

    def get_run(self, run_id: str) -> RunRecord:
        with self._read() as c:
            return self._get_run(c, run_id)

    def _get_run(self, c: sqlite3.Connection, run_id: str) -> RunRecord:
        row = c.execute(f"SELECT {_RUN_COLUMNS} FROM runs r WHERE r.id = ?", (run_id,)).fetchone()
        if row is None:
            raise RunNotFound(f"no run {run_id!r}")
        return _run(row)

    def list_runs(self, *, state: RunState | str | None = None, station: str | None = None,
                  limit: int = 100) -> list[RunRecord]:
        """Newest first."""
        where, args = [], []
        if state is not None:
            where.append("r.state = ?")
            args.append(RunState(state).value)
        if station is not None:
            where.append("r.station = ?")
            args.append(station)
        sql = f"SELECT {_RUN_COLUMNS} FROM runs r"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY r.created DESC, r.n DESC LIMIT ?"
        with self._read() as c:
            return [_run(row) for row in c.execute(sql, (*args, int(limit)))]

    def next_queued(self, station: str, now: datetime | None = None) -> RunRecord | None:
        """The station's first queued run in queue order whose ``scheduled_for`` is not in the future."""
        now_text = _iso(now or utcnow())
        with self._read() as c:
            row = c.execute(
                f"SELECT {_RUN_COLUMNS} FROM runs r WHERE r.state = 'queued' AND r.station = ?"
                " AND (r.scheduled_for IS NULL OR r.scheduled_for <= ?) ORDER BY r.queue_rank, r.n LIMIT 1",
                (station, now_text)).fetchone()
        return None if row is None else _run(row)

    def reorder_queue(self, station: str, order: list[str]) -> list[RunRecord]:
        """Put the station's queued runs in ``order`` (run ids); returns the queue in its new order.

        ``order`` must name every queued run of the station exactly once (ValueError otherwise),
        so that a reorder based on a stale list is refused rather than half applied.
        """
        with self._write() as c:
            queued = [row["id"] for row in c.execute(
                "SELECT id FROM runs WHERE state = 'queued' AND station = ? ORDER BY queue_rank, n", (station,))]
            if sorted(order) != sorted(queued) or len(set(order)) != len(order):
                raise ValueError(f"the new order must name each queued run of station {station!r} once; "
                                 f"queued now: {queued}")
            for rank, run_id in enumerate(order, start=1):
                c.execute("UPDATE runs SET queue_rank = ? WHERE id = ?", (-len(order) + rank, run_id))
            # ranks stay below every later run's (their rank is their row number, >= 1)
            return [self._get_run(c, run_id) for run_id in order]

    def set_state(self, run_id: str, state: RunState | str, message: str | None = None) -> RunRecord:
        """Move a run to ``state`` (its message becomes ``message``); TransitionError if ALLOWED says no."""
        state = RunState(state)
        with self._write() as c:
            row = c.execute("SELECT state FROM runs WHERE id = ?", (run_id,)).fetchone()
            if row is None:
                raise RunNotFound(f"no run {run_id!r}")
            current = RunState(row["state"])
            if state not in ALLOWED[current]:
                raise TransitionError(run_id, current, state)
            c.execute("UPDATE runs SET state = ?, message = ?, updated = ? WHERE id = ?",
                      (state.value, message, _iso(utcnow()), run_id))
            return self._get_run(c, run_id)

    def mark_interrupted(self, *, station: str | None = None) -> list[str]:
        """On process start: every run left running, paused, waiting or aborting becomes interrupted.

        Each gets a ``state`` event. ``station`` limits it to one station's runs (for a process
        that hosts only that station's engine).
        """
        active = tuple(s.value for s in ACTIVE)
        sql = f"SELECT id, state FROM runs WHERE state IN ({','.join('?' * len(active))})"
        args: list[Any] = list(active)
        if station is not None:
            sql += " AND station = ?"
            args.append(station)
        now = _iso(utcnow())
        with self._write() as c:
            rows = c.execute(sql + " ORDER BY n", args).fetchall()
            for row in rows:
                message = f"interrupted while {row['state']} (the process stopped)"
                c.execute("UPDATE runs SET state = 'interrupted', message = ?, updated = ? WHERE id = ?",
                          (message, now, row["id"]))
                self._append_event(c, row["id"], "state",
                                   {"state": RunState.interrupted.value, "message": message}, now)
        return [row["id"] for row in rows]

    # steps

    def start_step(self, run_id: str, name: str) -> None:
        """Record that a step starts (again): running, outputs cleared, attempts + 1."""
        now = _iso(utcnow())
        with self._write() as c:
            self._require_run(c, run_id)
            c.execute(
                "INSERT INTO steps (run_id, name, state, outputs, started, attempts) VALUES (?, ?, 'running', '{}', ?, 1)"
                " ON CONFLICT (run_id, name) DO UPDATE SET state = 'running', outputs = '{}', started = excluded.started,"
                " finished = NULL, message = NULL, attempts = attempts + 1",
                (run_id, name, now))

    def finish_step(self, run_id: str, name: str, outputs: dict) -> None:
        text = dumps(outputs)
        self._end_step(run_id, name, "done", text, None)

    def fail_step(self, run_id: str, name: str, message: str) -> None:
        self._end_step(run_id, name, "failed", "{}", message)

    def skip_step(self, run_id: str, name: str, message: str | None = None) -> None:
        """Record a step as skipped (not needed for this run); the engine does not run it on resume."""
        now = _iso(utcnow())
        with self._write() as c:
            self._require_run(c, run_id)
            c.execute(
                "INSERT INTO steps (run_id, name, state, outputs, finished, message) VALUES (?, ?, 'skipped', '{}', ?, ?)"
                " ON CONFLICT (run_id, name) DO UPDATE SET state = 'skipped', outputs = '{}',"
                " finished = excluded.finished, message = excluded.message",
                (run_id, name, now, message))

    def _end_step(self, run_id: str, name: str, state: str, outputs: str, message: str | None) -> None:
        with self._write() as c:
            cur = c.execute(
                "UPDATE steps SET state = ?, outputs = ?, finished = ?, message = ?"
                " WHERE run_id = ? AND name = ? AND state = 'running'",
                (state, outputs, _iso(utcnow()), message, run_id, name))
            if cur.rowcount != 1:
                self._require_run(c, run_id)
                raise StoreError(f"run {run_id}: step {name!r} is not running")

    def steps(self, run_id: str) -> list[StepRecord]:
        """In the order they were first started."""
        with self._read() as c:
            rows = c.execute("SELECT * FROM steps WHERE run_id = ? ORDER BY n", (run_id,)).fetchall()
        return [StepRecord(name=r["name"], state=r["state"], outputs=json.loads(r["outputs"]),
                           started=_time(r["started"]), finished=_time(r["finished"]), message=r["message"],
                           attempts=r["attempts"]) for r in rows]

    def step_outputs(self, run_id: str) -> dict[str, dict]:
        with self._read() as c:
            rows = c.execute("SELECT name, outputs FROM steps WHERE run_id = ? AND state = 'done' ORDER BY n",
                             (run_id,)).fetchall()
        return {r["name"]: json.loads(r["outputs"]) for r in rows}

    # frames

    def add_frame(self, run_id: str, frame: FrameRecord) -> None:
        """Record a frame; DuplicateFrame (store unchanged) if its id is already recorded for the run."""
        with self._write() as c:
            self._require_run(c, run_id)
            try:
                c.execute(
                    "INSERT INTO frames (run_id, frame_id, camera, kind, file, sha256, reading_main_deg,"
                    " reading_aux_deg, extra, recorded_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (run_id, frame.frame_id, frame.camera, frame.kind, frame.file, frame.sha256,
                     frame.reading_main_deg, frame.reading_aux_deg, dumps(frame.extra), _iso(frame.recorded_at)))
            except sqlite3.IntegrityError as exc:
                if "UNIQUE" in str(exc):
                    raise DuplicateFrame(f"run {run_id}: frame {frame.frame_id!r} is already recorded") from exc
                raise

    def frames(self, run_id: str) -> list[FrameRecord]:
        """In the order they were recorded."""
        with self._read() as c:
            rows = c.execute("SELECT * FROM frames WHERE run_id = ? ORDER BY n", (run_id,)).fetchall()
        return [FrameRecord(frame_id=r["frame_id"], camera=r["camera"], kind=r["kind"], file=r["file"],
                            sha256=r["sha256"], reading_main_deg=r["reading_main_deg"],
                            reading_aux_deg=r["reading_aux_deg"], extra=json.loads(r["extra"]),
                            recorded_at=datetime.fromisoformat(r["recorded_at"])) for r in rows]

    # events

    def append_event(self, run_id: str, type: str, payload: dict, *, time: datetime | None = None) -> int:
        """Append an event; returns its per-run sequence number (1, 2, ...)."""
        text = dumps(payload)
        with self._write() as c:
            self._require_run(c, run_id)
            return self._append_event(c, run_id, type, text, _iso(time or utcnow()))

    @staticmethod
    def _append_event(c: sqlite3.Connection, run_id: str, type: str, payload: dict | str, time: str) -> int:
        seq = c.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM events WHERE run_id = ?", (run_id,)).fetchone()[0]
        c.execute("INSERT INTO events (run_id, seq, time, type, payload) VALUES (?, ?, ?, ?, ?)",
                  (run_id, seq, time, type, payload if isinstance(payload, str) else dumps(payload)))
        return seq

    def events(self, run_id: str, after: int = 0, limit: int = 1000) -> list[EventRecord]:
        """Events with seq > ``after``, oldest first, at most ``limit``."""
        with self._read() as c:
            rows = c.execute("SELECT * FROM events WHERE run_id = ? AND seq > ? ORDER BY seq LIMIT ?",
                             (run_id, int(after), int(limit))).fetchall()
        return [EventRecord(run_id=run_id, seq=r["seq"], time=datetime.fromisoformat(r["time"]), type=r["type"],
                            payload=json.loads(r["payload"])) for r in rows]

    # helpers

    @staticmethod
    def _require_run(c: sqlite3.Connection, run_id: str) -> None:
        if c.execute("SELECT 1 FROM runs WHERE id = ?", (run_id,)).fetchone() is None:
            raise RunNotFound(f"no run {run_id!r}")


def _read_version(c: sqlite3.Connection) -> int:
    exists = c.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'schema_version'").fetchone()
    if not exists:
        return 0
    row = c.execute("SELECT MAX(version) FROM schema_version").fetchone()
    return row[0] or 0


def _statements(script: str) -> list[str]:
    return [s.strip() for s in script.split(";") if s.strip()]


def _run(row: sqlite3.Row) -> RunRecord:
    return RunRecord(id=row["id"], state=RunState(row["state"]), config=json.loads(row["config"]),
                     station=row["station"], requested_by=row["requested_by"],
                     created=datetime.fromisoformat(row["created"]), updated=datetime.fromisoformat(row["updated"]),
                     scheduled_for=_time(row["scheduled_for"]), message=row["message"],
                     queue_position=row["queue_position"])
