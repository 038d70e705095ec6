"""The run store on real SQLite files: transitions, interruption, frames, steps, events,
concurrent readers in another process (WAL), threads, and schema migration."""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import subprocess
import sys
import threading
import time
from collections import deque
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest
from pydantic import ValidationError

from procedures.store import (
    ALLOWED,
    SCHEMA_VERSION,
    DuplicateFrame,
    FrameRecord,
    RunNotFound,
    RunState,
    SqliteRunStore,
    StoreError,
    TransitionError,
    dumps,
)

REPO = Path(__file__).resolve().parents[1]
S = RunState

# The table as the design states it, written out independently of the code under test.
EXPECTED = {
    S.queued: {S.running, S.aborted},
    S.running: {S.paused, S.waiting_for_operator, S.aborting, S.failed, S.done, S.interrupted},
    S.paused: {S.running, S.aborting, S.interrupted},
    S.waiting_for_operator: {S.running, S.paused, S.aborting, S.interrupted},
    S.aborting: {S.aborted, S.failed, S.interrupted},  # interrupted: a crash while aborting
    S.interrupted: {S.running, S.aborted},
    S.aborted: set(), S.failed: set(), S.done: set(),
}
# A way from queued to every state, through allowed transitions only.
PATH = {
    S.queued: [], S.running: [S.running], S.paused: [S.running, S.paused],
    S.waiting_for_operator: [S.running, S.waiting_for_operator], S.aborting: [S.running, S.aborting],
    S.interrupted: [S.running, S.interrupted], S.aborted: [S.aborted], S.failed: [S.running, S.failed],
    S.done: [S.running, S.done],
}


@pytest.fixture
def store(tmp_path):
    s = SqliteRunStore(tmp_path / "runs.sqlite")
    yield s
    s.close()


def new_run(store, state=S.queued, station="bench-1", **kw):
    run_id = store.create_run({"scenario": "paper", "n": 1}, station=station, requested_by="tech", **kw)
    for s in PATH[state]:
        store.set_state(run_id, s)
    assert store.get_run(run_id).state is state
    return run_id


def frame(fid, camera="x", kind="turntable", main=15.0, aux=0.0, **kw):
    return FrameRecord(frame_id=fid, camera=camera, kind=kind, file=f"images/{camera}/{fid}.png",
                       sha256=hashlib.sha256(fid.encode()).hexdigest(), reading_main_deg=main,
                       reading_aux_deg=aux, **kw)


# --- runs and transitions --------------------------------------------------------------------

def test_the_table_is_the_designed_one():
    assert ALLOWED == EXPECTED
    assert set(ALLOWED) == set(RunState)


@pytest.mark.parametrize("current", list(RunState))
def test_every_transition_is_allowed_or_refused_per_the_table(store, current):
    for wanted in RunState:
        run_id = new_run(store, current)
        before = store.get_run(run_id)
        if wanted in EXPECTED[current]:
            after = store.set_state(run_id, wanted, f"to {wanted.value}")
            assert after.state is wanted and store.get_run(run_id).message == f"to {wanted.value}"
            assert store.get_run(run_id).updated >= before.updated
        else:
            with pytest.raises(TransitionError) as err:
                store.set_state(run_id, wanted, "nope")
            assert err.value.current is current and err.value.wanted is wanted
            assert store.get_run(run_id) == before  # unchanged


def test_create_get_and_list_runs(store):
    later = datetime(2030, 1, 1, 8, 0, tzinfo=timezone.utc)
    a = store.create_run({"k": [1, 2]}, station="bench-1", requested_by="ana")
    b = store.create_run({}, station="bench-1", requested_by="bo", scheduled_for=later)
    c = store.create_run({}, station="bench-2", requested_by="cy")
    rec = store.get_run(a)
    assert (rec.id, rec.state, rec.config, rec.station, rec.requested_by) == (a, S.queued, {"k": [1, 2]}, "bench-1", "ana")
    assert rec.created.tzinfo is not None and rec.created.utcoffset() == timedelta(0)
    assert rec.scheduled_for is None and store.get_run(b).scheduled_for == later
    assert [r.queue_position for r in (store.get_run(a), store.get_run(b), store.get_run(c))] == [1, 2, 1]
    assert [r.id for r in store.list_runs()] == [c, b, a]  # newest first
    assert [r.id for r in store.list_runs(station="bench-1")] == [b, a]
    assert [r.id for r in store.list_runs(limit=1)] == [c]
    store.set_state(a, S.running)
    assert store.get_run(a).queue_position is None and store.get_run(b).queue_position == 1
    assert [r.id for r in store.list_runs(state="running")] == [a]
    assert store.next_queued("bench-1") is None  # b is scheduled for later
    assert store.next_queued("bench-1", now=later).id == b
    with pytest.raises(RunNotFound):
        store.get_run("nope")
    with pytest.raises(RunNotFound):
        store.set_state("nope", S.running)


def test_mark_interrupted_takes_every_active_run_and_only_those(store):
    runs = {state: new_run(store, state) for state in RunState}
    other = new_run(store, S.running, station="bench-2")
    marked = store.mark_interrupted(station="bench-1")
    active = {S.running, S.paused, S.waiting_for_operator, S.aborting}
    assert sorted(marked) == sorted(runs[s] for s in active)
    for state, run_id in runs.items():
        rec = store.get_run(run_id)
        if state in active:
            assert rec.state is S.interrupted and state.value in rec.message
            assert store.events(run_id)[-1].payload == {"state": "interrupted", "message": rec.message}
        else:
            assert rec.state is state
    assert store.get_run(other).state is S.running
    assert store.mark_interrupted() == [other]
    assert store.mark_interrupted() == []


# --- steps -------------------------------------------------------------------------------

def test_steps_record_start_finish_fail_and_restart(store):
    run_id = new_run(store, S.running)
    store.start_step(run_id, "prepare")
    store.finish_step(run_id, "prepare", {"token": 7, "angles_deg": [1.5, 2.5]})
    store.start_step(run_id, "capture")
    store.fail_step(run_id, "capture", "camera x timed out")
    store.skip_step(run_id, "verify", "not asked for")
    steps = store.steps(run_id)
    assert [(s.name, s.state, s.message) for s in steps] == [
        ("prepare", "done", None), ("capture", "failed", "camera x timed out"), ("verify", "skipped", "not asked for")]
    assert steps[0].outputs == {"token": 7, "angles_deg": [1.5, 2.5]} and steps[0].finished >= steps[0].started
    assert store.step_outputs(run_id) == {"prepare": {"token": 7, "angles_deg": [1.5, 2.5]}}
    store.start_step(run_id, "capture")  # a re-run: running again, counted, place kept
    again = store.steps(run_id)[1]
    assert (again.name, again.state, again.attempts, again.message, again.finished) == ("capture", "running", 2, None, None)
    with pytest.raises(StoreError):
        store.finish_step(run_id, "never-started", {})
    with pytest.raises(StoreError):
        store.finish_step(run_id, "prepare", {})  # done already
    with pytest.raises(TypeError):
        store.finish_step(run_id, "capture", {"bad": object()})
    assert store.steps(run_id)[1].state == "running"  # the refused call changed nothing


def test_json_holds_numpy_values(store):
    np = pytest.importorskip("numpy")
    run_id = new_run(store, S.running)
    store.start_step(run_id, "s")
    store.finish_step(run_id, "s", {"a": np.float32(1.5), "v": np.arange(3), "m": np.eye(2)})
    assert store.step_outputs(run_id)["s"] == {"a": 1.5, "v": [0, 1, 2], "m": [[1.0, 0.0], [0.0, 1.0]]}
    assert json.loads(dumps({"t": datetime(2026, 1, 1, tzinfo=timezone.utc)})) == {"t": "2026-01-01T00:00:00.000000+00:00"}


# --- frames ------------------------------------------------------------------------------

def test_frames_are_unique_per_run_and_kept_in_order(store):
    run_id, other = new_run(store, S.running), new_run(store, S.running)
    ids = [f"x-tt-{i:02d}" for i in (3, 1, 2)]
    for fid in ids:
        store.add_frame(run_id, frame(fid, extra={"exposure_us": 800}))
    store.add_frame(run_id, frame("x-free-01", kind="free", main=None, aux=None))
    before = store.frames(run_id)
    assert [f.frame_id for f in before] == [*ids, "x-free-01"]
    assert before[0].extra == {"exposure_us": 800} and before[0].reading_main_deg == 15.0
    assert before[3].reading_main_deg is None and before[3].reading_aux_deg is None

    twin = FrameRecord(frame_id="x-tt-01", camera="y", kind="turntable", file="images/y/other.png",
                       sha256="0" * 64, reading_main_deg=99.0)
    with pytest.raises(DuplicateFrame):
        store.add_frame(run_id, twin)
    assert store.frames(run_id) == before  # unchanged
    store.add_frame(other, twin)  # the same id in another run is another frame
    assert [f.frame_id for f in store.frames(other)] == ["x-tt-01"]
    with pytest.raises(RunNotFound):
        store.add_frame("nope", twin)


@pytest.mark.parametrize("bad", [
    {"file": "/abs/x.png"}, {"file": "../x.png"}, {"file": "images\\x.png"}, {"sha256": "abc"},
    {"kind": "turntable", "reading_main_deg": None},
])
def test_frame_records_refuse_what_cannot_be_right(bad):
    fields = dict(frame_id="f", camera="x", kind="free", file="images/x/f.png", sha256="a" * 64) | bad
    with pytest.raises(ValidationError):
        FrameRecord(**fields)


# --- events ------------------------------------------------------------------------------

def test_event_sequence_numbers_increase_per_run(store):
    a, b = new_run(store), new_run(store)
    seqs = {a: [], b: []}
    for i in range(6):
        run_id = a if i % 3 else b
        seqs[run_id].append(store.append_event(run_id, "progress", {"done": i}))
    assert seqs == {a: [1, 2, 3, 4], b: [1, 2]}
    events = store.events(a)
    assert [e.seq for e in events] == [1, 2, 3, 4] and [e.payload["done"] for e in events] == [1, 2, 4, 5]
    assert all(e.run_id == a and e.type == "progress" for e in events)
    assert [e.time for e in events] == sorted(e.time for e in events)
    assert [e.seq for e in store.events(a, after=2)] == [3, 4]
    assert [e.seq for e in store.events(a, after=1, limit=2)] == [2, 3]
    with pytest.raises(RunNotFound):
        store.append_event("nope", "x", {})


def test_threads_share_one_store(store):
    run_id = new_run(store, S.running)
    errors = []

    def work(k):
        try:
            for i in range(25):
                store.append_event(run_id, "t", {"k": k, "i": i})
                store.add_frame(run_id, frame(f"{k}-{i}"))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=20)
    assert not errors
    assert [e.seq for e in store.events(run_id)] == list(range(1, 101))
    assert len(store.frames(run_id)) == 100


# --- another process, WAL ----------------------------------------------------------------

WRITER = """
import hashlib, sys
from procedures.store import FrameRecord, SqliteRunStore
store = SqliteRunStore(sys.argv[1])
run_id, n = sys.argv[2], int(sys.argv[3])
print("ready", flush=True)
sys.stdin.readline()
for i in range(n):
    fid = f"f{i:04d}"
    store.add_frame(run_id, FrameRecord(frame_id=fid, camera="x", kind="free", file=f"images/x/{fid}.png",
                                        sha256=hashlib.sha256(fid.encode()).hexdigest(), extra={"i": i}))
    store.append_event(run_id, "frame", {"frame_id": fid})
store.set_state(run_id, "done")
"""


def test_a_second_process_reads_consistent_data_while_the_first_writes(tmp_path):
    path, n = tmp_path / "runs.sqlite", 300
    store = SqliteRunStore(path)
    run_id = new_run(store, S.running)
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(path), run_id, str(n)], cwd=REPO,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "ready"
        writer.stdin.write("go\n")
        writer.stdin.flush()
        seen, counts = [], deque(maxlen=1)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            frames = store.frames(run_id)
            events = store.events(run_id, limit=10_000)
            ids = [f.frame_id for f in frames]
            assert ids == [f"f{i:04d}" for i in range(len(ids))]  # a prefix: nothing missing, nothing torn
            assert all(f.extra == {"i": i} for i, f in enumerate(frames))
            assert [e.seq for e in events] == list(range(1, len(events) + 1))
            if counts:
                assert len(ids) >= counts[-1]  # never goes back
            counts.append(len(ids))
            seen.append(len(ids))
            if store.get_run(run_id).state is S.done:
                break
        assert writer.wait(timeout=15) == 0
    finally:
        writer.kill()
        writer.wait()
        writer.stdin.close()
        writer.stdout.close()
    assert store.get_run(run_id).state is S.done and len(store.frames(run_id)) == n
    assert len(set(seen)) > 2, f"the reader saw too few intermediate states: {sorted(set(seen))}"
    with store._connection() as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    store.close()


# --- schema ------------------------------------------------------------------------------

V1 = """
CREATE TABLE schema_version (version INTEGER NOT NULL);
INSERT INTO schema_version VALUES (1);
CREATE TABLE runs (n INTEGER PRIMARY KEY, id TEXT NOT NULL UNIQUE, state TEXT NOT NULL, config TEXT NOT NULL,
    station TEXT NOT NULL, requested_by TEXT NOT NULL, created TEXT NOT NULL, updated TEXT NOT NULL, message TEXT);
CREATE TABLE steps (n INTEGER PRIMARY KEY, run_id TEXT NOT NULL REFERENCES runs(id) ON DELETE CASCADE,
    name TEXT NOT NULL, state TEXT NOT NULL, outputs TEXT NOT NULL DEFAULT '{}', started TEXT, finished TEXT,
    message TEXT, UNIQUE (run_id, name));
CREATE TABLE frames (n INTEGER PRIMARY KEY, run_id TEXT NOT NULL REFERENCES runs(id) ON DELETE CASCADE,
    frame_id TEXT NOT NULL, camera TEXT NOT NULL, kind TEXT NOT NULL, file TEXT NOT NULL, sha256 TEXT NOT NULL,
    reading_main_deg REAL, reading_aux_deg REAL, extra TEXT NOT NULL DEFAULT '{}', recorded_at TEXT NOT NULL,
    UNIQUE (run_id, frame_id));
CREATE TABLE events (run_id TEXT NOT NULL REFERENCES runs(id) ON DELETE CASCADE, seq INTEGER NOT NULL,
    time TEXT NOT NULL, type TEXT NOT NULL, payload TEXT NOT NULL DEFAULT '{}', PRIMARY KEY (run_id, seq))
    WITHOUT ROWID;
INSERT INTO runs (id, state, config, station, requested_by, created, updated, message) VALUES
    ('old-run', 'paused', '{"scenario": "paper"}', 'bench-1', 'tech', '2026-12-01T08:00:00.000000+00:00',
     '2026-12-01T08:05:00.000000+00:00', 'paused by request');
INSERT INTO steps (run_id, name, state, outputs, started, finished) VALUES
    ('old-run', 'prepare', 'done', '{"token": 1}', '2026-12-01T08:00:01.000000+00:00', '2026-12-01T08:00:02.000000+00:00');
INSERT INTO events (run_id, seq, time, type, payload) VALUES
    ('old-run', 1, '2026-12-01T08:00:00.000000+00:00', 'state', '{"state": "running"}');
"""


def test_a_new_file_has_the_current_schema_version(store):
    assert store.schema_version() == SCHEMA_VERSION >= 2
    conn = sqlite3.connect(store.path)
    assert conn.execute("SELECT version FROM schema_version").fetchall() == [(SCHEMA_VERSION,)]
    conn.close()


def test_a_version_1_file_is_migrated_and_keeps_its_runs(tmp_path):
    path = tmp_path / "old.sqlite"
    conn = sqlite3.connect(path)
    conn.executescript(V1)
    conn.close()
    store = SqliteRunStore(path)
    assert store.schema_version() == SCHEMA_VERSION
    old = store.get_run("old-run")
    assert (old.state, old.config, old.message, old.scheduled_for) == (S.paused, {"scenario": "paper"},
                                                                       "paused by request", None)
    [step] = store.steps("old-run")
    assert (step.name, step.state, step.outputs, step.attempts) == ("prepare", "done", {"token": 1}, 1)
    assert store.append_event("old-run", "state", {"state": "running"}) == 2
    store.set_state("old-run", S.running)
    new = store.create_run({}, station="bench-1", requested_by="tech", scheduled_for=datetime(2030, 1, 1))
    assert store.get_run(new).scheduled_for == datetime(2030, 1, 1, tzinfo=timezone.utc)
    store.close()
    assert SqliteRunStore(path).schema_version() == SCHEMA_VERSION  # opening again changes nothing


def test_a_file_from_a_newer_version_is_refused(tmp_path):
    path = tmp_path / "future.sqlite"
    SqliteRunStore(path).close()
    conn = sqlite3.connect(path)
    conn.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION + 1,))
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match="newer"):
        SqliteRunStore(path)


# --- resources and hostile input (issue 14) -----------------------------------------------

def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def test_threads_that_come_and_go_leave_no_connection_open(tmp_path):
    """Issue 14.1: each thread that read once used to keep its connection (2 fds) for good."""
    store = SqliteRunStore(tmp_path / "runs.sqlite", max_connections=4)
    run_id = store.create_run({}, station="s", requested_by="t")
    store.get_run(run_id)
    baseline = _open_fds()
    for _ in range(3):
        threads = [threading.Thread(target=store.get_run, args=(run_id,)) for _ in range(50)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(20)
        assert store.connection_count() <= 4
        # at most the pool's 4 connections (the database and its WAL each) beyond the first one
        assert _open_fds() <= baseline + 2 * 3
    store.close()
    assert store.connection_count() == 0
    with pytest.raises(StoreError, match="closed"):
        store.get_run(run_id)


def test_a_transaction_waits_for_a_free_connection_and_the_store_stays_consistent(tmp_path):
    store = SqliteRunStore(tmp_path / "runs.sqlite", max_connections=2)
    run_id = store.create_run({}, station="s", requested_by="t")
    errors: list[Exception] = []

    def work(k: int) -> None:
        try:
            for i in range(10):
                store.append_event(run_id, "t", {"k": k, "i": i})
                store.events(run_id)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors
    assert [e.seq for e in store.events(run_id)] == list(range(1, 81))
    assert store.connection_count() <= 2
    store.close()


@pytest.mark.parametrize("text", ["9999-12-31T23:59:59-23:59", "0001-01-01T00:00:00+23:59"])
def test_a_time_outside_utc_years_is_a_value_error_and_changes_nothing(store, text):
    with pytest.raises(ValueError, match="outside years 1..9999"):
        store.create_run({}, station="s", requested_by="t", scheduled_for=datetime.fromisoformat(text))
    assert store.list_runs() == []
