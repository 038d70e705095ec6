"""The engine with fake steps, a real SQLite store and real asyncio: states, outputs, operator
prompts with guidance, deferred pause, abort, failures, pauses asked by a step, cancellation,
live events, and resume after a SIGKILL in the middle of a capture."""

from __future__ import annotations

import asyncio
import hashlib
import os
import queue
import signal
import subprocess
import sys
import threading
from contextlib import asynccontextmanager
from pathlib import Path

import pytest

from procedures import (
    Engine,
    FrameRecord,
    PauseRequested,
    RunState,
    SqliteRunStore,
    Step,
    StepContext,
    StepFailed,
    TransitionError,
)

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
S = RunState
WAIT = 10.0  # the bound of every wait; each test takes a small fraction of it


def run_async(coro, timeout: float = WAIT):
    """Run ``coro`` in a fresh loop under a timeout; fail if it leaves a task running."""
    async def main():
        async with asyncio.timeout(timeout):
            result = await coro
        left = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        assert not left, f"tasks left running: {left}"
        return result
    return asyncio.run(main())


class FakeStation:
    """Devices that record what happens to them, in order (and the run's state at the cleanup)."""

    def __init__(self) -> None:
        self.log: list = []
        self.watch = None  # () -> state, read at the cleanup
        self.cleanup_error: Exception | None = None

    @asynccontextmanager
    async def open(self, config):
        self.log.append("open")
        try:
            yield self
        finally:
            self.log.append("close")

    async def cleanup(self, devices) -> None:
        assert devices is self
        self.log.append(("cleanup", self.watch() if self.watch else None))
        if self.cleanup_error:
            raise self.cleanup_error


class FnStep(Step):
    """A step that awaits ``fn(ctx)``; counts its executions."""

    title = "a fake step"

    def __init__(self, name: str, fn=None, *, operator: bool = False) -> None:
        self.name, self.fn, self.operator, self.runs = name, fn, operator, 0

    async def run(self, ctx: StepContext) -> dict:
        self.runs += 1
        return await self.fn(ctx) if self.fn else {"step": self.name}


@pytest.fixture
def store(tmp_path):
    s = SqliteRunStore(tmp_path / "runs.sqlite")
    yield s
    s.close()


@pytest.fixture
def station():
    return FakeStation()


@pytest.fixture
def make(store, station, tmp_path):
    def make(*steps: Step, **kw):
        engine = Engine(store, lambda config: list(steps), devices=station.open, runs_root=tmp_path / "runs",
                        cleanup=station.cleanup, **kw)
        run_id = store.create_run({"n": 3}, station="bench-1", requested_by="tech")
        station.watch = lambda: store.get_run(run_id).state
        return engine, run_id
    return make


async def until(sub, type: str, **payload):
    """The next event of that type (whose payload has those values)."""
    async for event in sub:
        if event.type == type and all(event.payload.get(k) == v for k, v in payload.items()):
            return event
    raise AssertionError(f"the subscription ended before a {type} event {payload}")


def states(events) -> list[str]:
    return [e.payload["state"] for e in events if e.type == "state"]


# --- the plain path ------------------------------------------------------------------------

def test_a_run_goes_queued_running_done_with_outputs_persisted(make, store, station, tmp_path):
    async def first(ctx):
        ctx.progress(1, 1, "one of one")
        return {"x": 1, "angles_deg": (1.0, 2.0)}

    async def second(ctx):
        assert ctx.outputs == {"first": {"x": 1, "angles_deg": [1.0, 2.0]}}  # as stored, not as returned
        assert ctx.folder == tmp_path / "runs" / ctx.run_id and ctx.folder.is_dir()
        assert ctx.devices is station and ctx.config == {"n": 3} and ctx.store is store
        return {"y": ctx.outputs["first"]["x"] + 1}

    engine, run_id = make(FnStep("first", first), FnStep("second", second))
    assert store.get_run(run_id).state is S.queued

    async def main():
        sub = engine.subscribe(run_id)
        state = await engine.run(run_id)
        return state, [e async for e in sub]  # a run's subscription ends with its final state

    state, live = run_async(main())
    assert state is S.done and store.get_run(run_id).state is S.done
    stored = store.events(run_id)
    assert live == stored and [e.seq for e in stored] == list(range(1, len(stored) + 1))
    assert [(e.type, e.payload.get("state") or e.payload.get("step")) for e in stored] == [
        ("state", "running"), ("step_started", "first"), ("progress", "first"), ("step_finished", "first"),
        ("step_started", "second"), ("step_finished", "second"), ("state", "done")]
    assert stored[2].payload == {"step": "first", "done": 1, "total": 1, "message": "one of one"}
    assert store.step_outputs(run_id) == {"first": {"x": 1, "angles_deg": [1.0, 2.0]}, "second": {"y": 2}}
    assert [(s.name, s.state, s.attempts) for s in store.steps(run_id)] == [("first", "done", 1), ("second", "done", 1)]
    assert station.log == ["open", ("cleanup", S.running), "close"]
    log = (tmp_path / "runs" / run_id / "run.log").read_text()
    assert "step_finished" in log and "state done" in log
    assert run_async(engine.run(run_id)) is S.done and len(station.log) == 3  # finished: left alone


def test_a_run_is_not_run_twice_at_once(make, store):
    async def wait(ctx):
        await ctx.operator("wait")
        return {}

    engine, run_id = make(FnStep("wait", wait))

    async def main():
        sub = engine.subscribe(run_id)
        task = asyncio.create_task(engine.run(run_id))
        await until(sub, "operator_prompt")
        with pytest.raises(RuntimeError):
            await engine.run(run_id)
        other = Engine(store, lambda c: [], devices=FakeStation().open, runs_root=Path(store.path).parent / "x")
        with pytest.raises(TransitionError):  # the store says another engine has it
            await other.run(run_id)
        engine.abort(run_id)
        return await task

    assert run_async(main()) is S.aborted


# --- operator steps ------------------------------------------------------------------------

def test_an_operator_step_waits_streams_guidance_and_continues_with_the_inputs(make, store):
    calls = 0

    async def guidance():
        nonlocal calls
        calls += 1
        if calls == 2:
            raise RuntimeError("accelerometer busy")
        return {"tilt_deg": calls / 10, "instruction": "raise the left corner"}

    schema = {"type": "object", "required": ["accept"],
              "properties": {"accept": {"type": "boolean"}, "reason": {"type": "string"}}}

    async def level(ctx):
        return {"inputs": await ctx.operator("Level the board", guidance=guidance, interval_s=0.005, schema=schema)}

    engine, run_id = make(FnStep("level", level, operator=True))

    async def main():
        sub = engine.subscribe(run_id)
        task = asyncio.create_task(engine.run(run_id))
        prompt = await until(sub, "operator_prompt")
        assert prompt.payload == {"step": "level", "prompt": "Level the board", "schema": schema}
        run = store.get_run(run_id)
        assert (run.state, run.message) == (S.waiting_for_operator, "Level the board")
        guided, warnings = [], []
        async for e in sub:
            (guided if e.type == "guidance" else warnings if e.type == "warning" else []).append(e)
            if len(guided) >= 3 and warnings:
                break
        for step, bad in [("other", {"accept": True}), ("level", {"accept": "yes"}), ("level", {}), ("level", [1])]:
            with pytest.raises(ValueError):
                engine.confirm(run_id, step, bad)
        engine.confirm(run_id, "level", {"accept": True, "reason": "within tolerance"})
        with pytest.raises(ValueError):
            engine.confirm(run_id, "level", {"accept": True})  # answered already
        state = await task
        return state, guided, warnings, [e async for e in sub]

    state, guided, warnings, rest = run_async(main())
    assert state is S.done
    assert guided[0].payload == {"step": "level", "tilt_deg": 0.1, "instruction": "raise the left corner"}
    assert [g.payload["tilt_deg"] for g in guided[:2]] == [0.1, 0.3]  # call 2 failed
    assert warnings[0].payload == {"step": "level", "message": "guidance: RuntimeError: accelerometer busy"}
    assert store.step_outputs(run_id) == {"level": {"inputs": {"accept": True, "reason": "within tolerance"}}}
    confirmed = next(i for i, e in enumerate(rest) if e.type == "operator_confirmed")
    assert rest[confirmed].payload == {"step": "level", "inputs": {"accept": True, "reason": "within tolerance"}}
    assert not [e for e in rest[confirmed:] if e.type == "guidance"]  # guidance stops with the answer
    assert states(rest[confirmed:]) == ["running", "done"]


def test_a_pause_during_an_operator_wait_suspends_the_prompt_and_asks_again(make, store):
    async def ask(ctx):
        return await ctx.operator("Place the accelerometer")

    engine, run_id = make(FnStep("place", ask, operator=True))

    async def main():
        sub = engine.subscribe(run_id)
        task = asyncio.create_task(engine.run(run_id))
        await until(sub, "operator_prompt")
        engine.pause(run_id)
        await until(sub, "state", state="paused")
        with pytest.raises(ValueError):
            engine.confirm(run_id, "place", {})  # not waiting while paused
        engine.resume(run_id)
        await until(sub, "operator_prompt")
        assert store.get_run(run_id).state is S.waiting_for_operator
        engine.confirm(run_id, "place", {"placed": True})
        return await task

    assert run_async(main()) is S.done
    assert states(store.events(run_id)) == ["running", "waiting_for_operator", "paused", "running",
                                            "waiting_for_operator", "running", "done"]
    assert store.step_outputs(run_id) == {"place": {"placed": True}}


# --- pause and resume ----------------------------------------------------------------------

def test_pause_takes_effect_at_the_next_checkpoint_and_resume_continues(make, store):
    """The engine runs in its own thread and loop; pause, resume and the subscription come from another."""
    reached, gate, iterations = threading.Event(), threading.Event(), []

    async def loop_step(ctx):
        for i in range(5):
            await ctx.checkpoint()
            iterations.append(i)
            if i == 2:
                reached.set()
                while not gate.is_set():  # the step is busy: no checkpoint until the gate opens
                    await asyncio.sleep(0.001)
        return {"iterations": len(iterations)}

    step = FnStep("loop", loop_step)
    engine, run_id = make(step, FnStep("after"))
    result: list = []
    worker = threading.Thread(target=lambda: result.append(asyncio.run(engine.run(run_id))))

    async def main():
        sub = engine.subscribe(run_id)
        worker.start()
        assert await asyncio.to_thread(reached.wait, WAIT)
        engine.pause(run_id)
        assert store.get_run(run_id).state is S.running  # deferred to the checkpoint
        gate.set()
        paused = await until(sub, "state", state="paused")
        assert iterations == [0, 1, 2] and paused.payload["message"] == "paused by request during a fake step"
        assert store.get_run(run_id).state is S.paused
        engine.resume(run_id)
        await until(sub, "state", state="running")
        return [e async for e in sub]

    rest = run_async(main())
    worker.join(WAIT)
    assert result == [S.done] and iterations == [0, 1, 2, 3, 4] and step.runs == 1
    assert states(rest) == ["done"]
    assert store.step_outputs(run_id) == {"loop": {"iterations": 5}, "after": {"step": "after"}}


def test_a_step_asking_for_a_pause_is_paused_with_the_reason_and_rerun_on_resume(make, store, station):
    attempts = []

    async def flaky(ctx):
        attempts.append(ctx.attempt)
        if len(attempts) == 1:
            raise PauseRequested("turntable fault 12: drive overheated")
        return {"ok": True}

    engine, run_id = make(FnStep("first"), FnStep("move", flaky))

    async def main():
        sub = engine.subscribe(run_id)
        task = asyncio.create_task(engine.run(run_id))
        paused = await until(sub, "state", state="paused")
        assert paused.payload["message"] == "turntable fault 12: drive overheated"
        run = store.get_run(run_id)
        assert (run.state, run.message) == (S.paused, "turntable fault 12: drive overheated")
        engine.resume(run_id)
        return await task

    assert run_async(main()) is S.done
    assert attempts == [1, 2]
    assert [(s.name, s.state, s.attempts) for s in store.steps(run_id)] == [("first", "done", 1), ("move", "done", 2)]
    assert station.log == ["open", ("cleanup", S.running), "close"]  # the devices stay open through the pause


# --- abort -----------------------------------------------------------------------------------

def test_abort_mid_step_ends_aborted_after_cleanup(make, store, station):
    async def capture(ctx):
        while True:
            await ctx.checkpoint()
            await asyncio.sleep(0.002)

    later = FnStep("later")
    engine, run_id = make(FnStep("prepare"), FnStep("capture", capture), later)

    async def main():
        sub = engine.subscribe(run_id)
        task = asyncio.create_task(engine.run(run_id))
        await until(sub, "step_started", step="capture")
        await asyncio.to_thread(engine.abort, run_id)  # from another thread
        state = await task
        return state, [e async for e in sub]

    state, rest = run_async(main())
    assert state is S.aborted
    assert states(rest) == ["aborting", "aborted"]
    assert station.log == ["open", ("cleanup", S.aborting), "close"]
    assert [(s.name, s.state, s.message) for s in store.steps(run_id)] == [
        ("prepare", "done", None), ("capture", "failed", "aborted")]
    assert later.runs == 0
    engine.abort(run_id)  # idempotent once finished


def test_abort_cancels_a_step_that_reaches_no_checkpoint(make, store, station):
    async def stuck(ctx):
        await asyncio.Event().wait()  # e.g. a move that never reports back

    engine, run_id = make(FnStep("stuck", stuck), abort_grace_s=0.02)

    async def main():
        sub = engine.subscribe(run_id)
        task = asyncio.create_task(engine.run(run_id))
        await until(sub, "step_started")
        engine.abort(run_id)
        warning = await until(sub, "warning")
        assert warning.payload["step"] == "stuck" and "cancelled" in warning.payload["message"]
        return await task

    assert run_async(main()) is S.aborted
    assert station.log == ["open", ("cleanup", S.aborting), "close"]


def test_abort_while_waiting_for_the_operator_is_immediate(make, store, station):
    async def ask(ctx):
        await ctx.operator("Hold the board in front of camera x")
        raise AssertionError("not reached")

    engine, run_id = make(FnStep("free", ask, operator=True), abort_grace_s=None)  # no cancelling needed

    async def main():
        sub = engine.subscribe(run_id)
        task = asyncio.create_task(engine.run(run_id))
        await until(sub, "operator_prompt")
        engine.abort(run_id)
        return await task

    assert run_async(main()) is S.aborted
    assert states(store.events(run_id)) == ["running", "waiting_for_operator", "aborting", "aborted"]
    assert station.log == ["open", ("cleanup", S.aborting), "close"]


def test_an_abort_during_the_last_step_still_ends_the_run_aborted(make, store, station):
    engine = None

    async def last(ctx):
        engine.abort(ctx.run_id)
        await asyncio.sleep(0)  # the abort is handled (state aborting); no checkpoint follows
        return {"x": 1}

    engine, run_id = make(FnStep("last", last))
    assert run_async(engine.run(run_id)) is S.aborted
    assert store.step_outputs(run_id) == {"last": {"x": 1}}  # what it did is kept
    assert states(store.events(run_id)) == ["running", "aborting", "aborted"]
    assert station.log == ["open", ("cleanup", S.aborting), "close"]


def test_abort_of_a_run_not_executing_is_written_to_the_store(make, store):
    engine, run_id = make(FnStep("never"))
    engine.abort(run_id)
    assert store.get_run(run_id).state is S.aborted
    assert run_async(engine.run(run_id)) is S.aborted
    with pytest.raises(ValueError):
        engine.pause(run_id)


# --- failures ------------------------------------------------------------------------------

def test_a_step_raising_step_failed_fails_the_run_with_its_message_after_cleanup(make, store, station):
    async def solve(ctx):
        raise StepFailed("camera y has no turntable frames: cannot determine C_k_b")

    later = FnStep("later")
    engine, run_id = make(FnStep("first"), FnStep("solve", solve), later)
    assert run_async(engine.run(run_id)) is S.failed
    run = store.get_run(run_id)
    assert run.message == "camera y has no turntable frames: cannot determine C_k_b"
    assert [(s.name, s.state, s.message) for s in store.steps(run_id)][1] == ("solve", "failed", run.message)
    assert station.log == ["open", ("cleanup", S.running), "close"] and later.runs == 0
    assert store.events(run_id)[-2].type == "step_failed"


def test_an_unexpected_exception_fails_the_run_and_logs_the_traceback(make, store, station, tmp_path):
    async def broken(ctx):
        return {"x": 1 / 0}

    engine, run_id = make(FnStep("broken", broken))
    assert run_async(engine.run(run_id)) is S.failed
    assert store.get_run(run_id).message == "ZeroDivisionError: division by zero"
    log = (tmp_path / "runs" / run_id / "run.log").read_text()
    assert "Traceback" in log and "1 / 0" in log
    assert station.log == ["open", ("cleanup", S.running), "close"]


def test_a_failing_cleanup_fails_a_run_that_was_done(make, store, station):
    station.cleanup_error = RuntimeError("laser did not turn off")
    engine, run_id = make(FnStep("only"))
    assert run_async(engine.run(run_id)) is S.failed
    assert store.get_run(run_id).message == "cleanup failed: RuntimeError: laser did not turn off"
    assert station.log[-1] == "close"  # the devices are closed all the same
    assert store.step_outputs(run_id) == {"only": {"step": "only"}}


def test_cancelling_the_engine_leaves_the_run_interrupted_after_cleanup_and_it_resumes(make, store, station):
    entered = []

    async def long(ctx):
        entered.append(ctx.attempt)
        if ctx.attempt == 1:
            await asyncio.Event().wait()
        return {"attempt": ctx.attempt}

    first = FnStep("first")
    engine, run_id = make(first, FnStep("long", long))

    async def main():
        sub = engine.subscribe(run_id)
        task = asyncio.create_task(engine.run(run_id))
        await until(sub, "step_started", step="long")
        task.cancel()  # e.g. the service shutting down
        with pytest.raises(asyncio.CancelledError):
            await task
        assert store.get_run(run_id).state is S.interrupted
        return await engine.run(run_id)

    assert run_async(main()) is S.done
    assert first.runs == 1 and entered == [1, 2]
    assert station.log == ["open", ("cleanup", S.running), "close", "open", ("cleanup", S.running), "close"]
    assert states(store.events(run_id)) == ["running", "interrupted", "running", "done"]
    assert [e.payload["step"] for e in store.events(run_id) if e.type == "step_restored"] == ["first"]


# --- live events -----------------------------------------------------------------------------

def test_a_slow_subscriber_gets_a_lagged_marker_and_never_blocks_the_engine(make, store):
    async def chatty(ctx):
        for i in range(50):
            ctx.emit("tick", i=i)
        return {}

    engine, run_id = make(FnStep("chatty", chatty))

    async def main():
        slow = engine.subscribe(run_id, maxsize=4)
        everything = engine.subscribe()  # all runs
        assert await engine.run(run_id) is S.done  # nobody read meanwhile
        got = [e async for e in slow]
        everything.close()
        return got

    got = run_async(main())
    stored = store.events(run_id)
    assert got[0].type == "lagged" and got[0].seq == 0 and got[0].payload == {"dropped": len(stored) - 4}
    assert got[1:] == stored[-4:]


def test_a_subscriber_can_replay_from_a_sequence_number_without_gaps_or_repeats(make, store):
    engine, run_id = make(FnStep("a"), FnStep("b"))
    run_async(engine.run(run_id))
    stored = store.events(run_id)

    async def main():
        return [e async for e in engine.subscribe(run_id, after=3)]

    assert run_async(main()) == stored[3:]


# --- crash and resume --------------------------------------------------------------------------

def write_fsynced(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".part")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Prepare(Step):
    name, title = "prepare", "Preparing"

    async def run(self, ctx):
        with open(ctx.folder / "prepare.runs", "a") as f:
            f.write(f"{os.getpid()}\n")
        return {"token": f"pid-{os.getpid()}"}


class CaptureFrames(Step):
    """Takes frames one by one: file written and fsync'd, hashed, then recorded; skips recorded ones."""

    name, title = "capture", "Capturing turntable frames"

    def __init__(self, n: int, crash_at: int | None = None) -> None:
        self.n, self.crash_at = n, crash_at

    async def run(self, ctx):
        recorded = {f.frame_id for f in ctx.store.frames(ctx.run_id)}
        captured = []
        for i in range(self.n):
            await ctx.checkpoint()
            fid = f"x-tt-{i:03d}"
            if fid in recorded:
                continue
            data = f"image {fid}, attempt {ctx.attempt}, pid {os.getpid()}".encode()
            rel = f"images/x/{fid}.png"
            write_fsynced(ctx.folder / rel, data)
            if i == self.crash_at:
                print("WRITTEN", fid, flush=True)  # the parent kills us here: file on disk, not recorded
                await asyncio.sleep(WAIT)
            ctx.store.add_frame(ctx.run_id, FrameRecord(
                frame_id=fid, camera="x", kind="turntable", file=rel, sha256=hashlib.sha256(data).hexdigest(),
                reading_main_deg=15.0 * i, reading_aux_deg=0.0))
            captured.append(fid)
            ctx.progress(i + 1, self.n, fid)
        return {"frames": self.n, "captured_now": captured}


class Finish(Step):
    name, title = "finish", "Finishing"

    async def run(self, ctx):
        return {"token": ctx.outputs["prepare"]["token"], "frames": len(ctx.store.frames(ctx.run_id))}


def crash_engine(store, runs_root: Path, n: int, crash_at: int | None) -> Engine:
    @asynccontextmanager
    async def devices(config):
        yield {}

    async def cleanup(devices):
        with (runs_root / "cleanups").open("a") as f:
            f.write("cleanup\n")

    return Engine(store, lambda config: [Prepare(), CaptureFrames(n, crash_at), Finish()], devices=devices,
                  runs_root=runs_root, cleanup=cleanup)


def crash_child(db: str, runs_root: str, run_id: str, n: int, crash_at: int) -> None:
    """The first process: runs until the parent kills it in the middle of frame ``crash_at``."""
    store = SqliteRunStore(db)
    asyncio.run(crash_engine(store, Path(runs_root), n, crash_at).run(run_id))


def test_a_run_killed_mid_capture_resumes_without_losing_or_repeating_a_frame(tmp_path):
    db, runs_root, n, crash_at = tmp_path / "runs.sqlite", tmp_path / "runs", 12, 7
    runs_root.mkdir()
    store = SqliteRunStore(db)
    run_id = store.create_run({}, station="bench-1", requested_by="tech")
    code = (f"import sys; sys.path.insert(0, {str(TESTS)!r}); import test_engine; "
            f"test_engine.crash_child({str(db)!r}, {str(runs_root)!r}, {run_id!r}, {n}, {crash_at})")
    child = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    lines: queue.Queue = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(line) for line in child.stdout], daemon=True)
    reader.start()
    try:
        assert lines.get(timeout=WAIT).split() == ["WRITTEN", f"x-tt-{crash_at:03d}"]
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=WAIT) == -signal.SIGKILL
    finally:
        child.kill()
        child.wait()
        reader.join(WAIT)
        child.stdout.close()
    ids = [f"x-tt-{i:03d}" for i in range(n)]

    # the next process: what the crash left, then the resume
    store.close()
    store = SqliteRunStore(db)
    assert store.get_run(run_id).state is S.running
    assert [f.frame_id for f in store.frames(run_id)] == ids[:crash_at]
    assert (runs_root / run_id / f"images/x/x-tt-{crash_at:03d}.png").exists()  # written, never recorded
    assert store.mark_interrupted() == [run_id]
    assert store.get_run(run_id).state is S.interrupted

    assert run_async(crash_engine(store, runs_root, n, None).run(run_id)) is S.done
    frames = store.frames(run_id)
    assert [f.frame_id for f in frames] == ids  # none lost, none twice, in order
    for f in frames:
        assert hashlib.sha256((runs_root / run_id / f.file).read_bytes()).hexdigest() == f.sha256
    outputs = store.step_outputs(run_id)
    assert outputs["capture"] == {"frames": n, "captured_now": ids[crash_at:]}
    assert outputs["prepare"] == {"token": f"pid-{child.pid}"} and outputs["finish"] == {"token": f"pid-{child.pid}",
                                                                                        "frames": n}
    assert (runs_root / run_id / "prepare.runs").read_text() == f"{child.pid}\n"  # not run again
    assert [(s.name, s.attempts) for s in store.steps(run_id)] == [("prepare", 1), ("capture", 2), ("finish", 1)]
    assert states(store.events(run_id)) == ["running", "interrupted", "running", "done"]
    assert (runs_root / "cleanups").read_text() == "cleanup\n"  # the killed process could not clean up
    store.close()


def test_a_run_may_name_its_own_folder(tmp_path):
    """``mfns run --out DIR``: the run's config names the folder; resume finds it again from the store."""
    from procedures.engine import Engine
    from procedures.store import SqliteRunStore
    store = SqliteRunStore(tmp_path / "runs.sqlite")
    run_id = store.create_run({"folder": str(tmp_path / "mine")}, station="s", requested_by="t")
    engine = Engine(store, lambda c: [], devices=None, runs_root=tmp_path / "root")
    assert engine.folder_of(store.get_run(run_id)) == tmp_path / "mine"
    other = store.create_run({}, station="s", requested_by="t")
    assert engine.folder_of(store.get_run(other)) == tmp_path / "root" / other


# --- recovery: redo a step short of data, refuse a confirm the step would refuse ---------------

def test_a_step_short_of_data_pauses_offers_a_redo_and_an_earlier_step_can_be_redone(make, store, station):
    from procedures.engine import RedoOffered
    attempts = []

    async def short(ctx):
        attempts.append(ctx.attempt)
        if len(attempts) == 1:
            raise RedoOffered("camera x: 3 free frames; Zhang's method needs at least 4")
        return {"ok": True}

    first, second = FnStep("first"), FnStep("second", short)
    engine, run_id = make(first, second, FnStep("third"))

    async def main():
        sub = engine.subscribe(run_id)
        task = asyncio.create_task(engine.run(run_id))
        offer = await until(sub, "redo_offered")
        paused = await until(sub, "state", state="paused")
        steps = {s.name: s for s in store.steps(run_id)}
        with pytest.raises(ValueError, match="cannot be redone"):
            engine.redo(run_id, "third")  # has not run
        detail = engine.redo_offer(run_id)
        assert engine.redo(run_id, "first") == "first"  # go back to the step before it
        return offer, paused, steps, detail, await task

    offer, paused, steps, detail, state = run_async(main())
    assert state is S.done
    assert offer.payload == {"step": "second", "message": "camera x: 3 free frames; Zhang's method needs at least 4",
                             "redoable": ["first", "second"]}
    assert detail == offer.payload and "a fake step failed" in paused.payload["message"]
    assert steps["second"].state == "failed" and steps["second"].message == offer.payload["message"]
    assert first.runs == 2 and attempts == [1, 2] and station.log == ["open", ("cleanup", S.running), "close"]
    assert [(s.name, s.state) for s in store.steps(run_id)] == [("first", "done"), ("second", "done"), ("third", "done")]


def test_a_confirm_the_step_would_refuse_is_refused_with_the_reason_and_the_prompt_waits(make, store):
    from procedures.engine import ConfirmRefused
    taken = {"frames": 3}

    def refusal(inputs):
        if taken["frames"] < 4:
            return f"{taken['frames']} frames; at least 4 are needed"
        return None

    async def ask(ctx):
        return await ctx.operator("Take frames", accept=refusal, requirements=lambda: {"frames": taken["frames"],
                                                                                       "min_frames": 4})

    engine, run_id = make(FnStep("frames", ask, operator=True))

    async def main():
        sub = engine.subscribe(run_id)
        task = asyncio.create_task(engine.run(run_id))
        await until(sub, "operator_prompt")
        before = engine.prompt_status(run_id, "frames")
        with pytest.raises(ConfirmRefused, match="at least 4 are needed"):
            engine.confirm(run_id, "frames", {})
        taken["frames"] = 4
        after = engine.prompt_status(run_id, "frames")
        engine.confirm(run_id, "frames", {})  # the same prompt, still waiting, now accepts
        return before, after, await task

    before, after, state = run_async(main())
    assert state is S.done
    assert before == {"frames": 3, "min_frames": 4, "confirm_allowed": False,
                      "confirm_refusal": "3 frames; at least 4 are needed"}
    assert after == {"frames": 4, "min_frames": 4, "confirm_allowed": True, "confirm_refusal": None}
