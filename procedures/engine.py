"""The procedure engine: runs a sequence of steps for one run, with deferred pause, abort,
operator prompts, live events, and cleanup as a contract.

What it guarantees (ARCHITECTURE.md, STYLE.md's notes on the Bluesky RunEngine):

- Every state change, step start/finish/failure and event is in the run store before the
  engine goes on; a step records its own frames there as it takes them. ``Engine.run`` on an
  ``interrupted`` run (``RunStore.mark_interrupted`` after a crash) skips the steps already
  done and re-runs the one that was cut short, which consults the store for what it already did.
- A pause is deferred to the next checkpoint (``ctx.checkpoint()``, ``ctx.operator()`` and
  between steps); an operator step is a wait with a message, answered by ``Engine.confirm``.
- An abort raises ``Aborted`` at the next checkpoint, and at once in a paused or operator
  wait; a step that reaches no checkpoint within ``abort_grace_s`` is cancelled.
- Whatever happens (done, abort, failure, cancellation), ``cleanup(devices)`` is awaited and
  then the devices context manager exits, before the run's final state is written.
- ``pause``, ``resume``, ``abort`` and ``confirm`` may be called from any thread.

Events (``EventRecord.type`` and payload): ``state`` {state, message}; ``step_started``
{step, title, operator, attempt}; ``step_finished`` {step, outputs}; ``step_failed`` {step,
message}; ``step_restored`` {step, state} (done before a resume, not run again);
``operator_prompt`` {step, prompt, schema}; ``operator_confirmed`` {step, inputs};
``guidance`` {step, **guidance()'s dict}; ``progress`` {step, done, total, message}; ``warning`` {step,
message}; ``redo_offered`` {step, message} (the step failed for want of data: the run is paused
and ``Engine.redo`` re-runs it); plus whatever steps emit. Every event is also a line in ``<run folder>/run.log``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import weakref
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import AbstractAsyncContextManager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from .store import ALLOWED, TERMINAL, EventRecord, RunRecord, RunState, RunStore, TransitionError, dumps, utcnow

log = logging.getLogger(__name__)

__all__ = ["Aborted", "StepFailed", "PauseRequested", "RedoOffered", "ConfirmRefused", "Step", "StepContext", "Engine",
           "Subscription", "ends_run"]


class Aborted(Exception):
    """Raised inside a step by ``ctx.checkpoint()`` / ``ctx.operator()`` when an abort was requested."""


class StepFailed(Exception):
    """A step fails the run with this message (the solver refused, a camera failed, ...)."""


class PauseRequested(Exception):
    """A step pauses the run with this reason (e.g. a device fault); resume re-runs the step from its start."""


class RedoOffered(PauseRequested):
    """A step cannot finish for want of data (too few free frames, the board not found, a refused
    solve): the step is recorded failed with this reason, the run pauses and offers to redo the step
    (``Engine.redo``; ``Engine.resume`` does the same). Nothing recorded before is lost: the step
    re-runs from its start and consults the store for what it already has."""


class ConfirmRefused(ValueError):
    """``Engine.confirm`` refused the inputs because the step would refuse them (the reason says why
    and what to do, e.g. fewer free frames than Zhang's method needs)."""


class _RedoFrom(Exception):
    """Internal: go back to an earlier step (``Engine.redo(run_id, step)``)."""

    def __init__(self, step: str) -> None:
        super().__init__(step)
        self.step = step


class Step(ABC):
    """One step of a sequence. ``run`` must be re-runnable: it consults the store for what is already done."""

    name: ClassVar[str]
    title: ClassVar[str]
    operator: ClassVar[bool] = False

    @abstractmethod
    async def run(self, ctx: "StepContext") -> dict[str, Any]:
        """Do the step; return JSON-able outputs (kept in the store, given to later steps as ctx.outputs)."""


# --- per-run control, shared with other threads ----------------------------------------

_PAUSE = object()  # an operator wait is woken with this when a pause is requested


@dataclass
class _Prompt:
    future: asyncio.Future
    schema: dict | None
    answered: bool = False
    accept: Callable[[dict], str | None] | None = None
    requirements: Callable[[], dict] | None = None


class _Control:
    """What other threads may ask of one executing run. Fields under ``lock``; futures touched on ``loop`` only."""

    def __init__(self, run_id: str, loop: asyncio.AbstractEventLoop, runlog: "_RunLog") -> None:
        self.run_id, self.loop, self.log = run_id, loop, runlog
        self.lock = threading.Lock()
        self.state: RunState = RunState.queued  # as last written by this engine
        self.pause_requested = False
        self.abort_requested = False
        self.finishing = False  # the steps are over: pause and abort no longer apply
        self.pause_future: asyncio.Future | None = None
        self.prompts: dict[str, _Prompt] = {}
        self.step_task: asyncio.Task | None = None
        self.step_name: str | None = None
        self.hard_aborted = False
        self.abort_timer: asyncio.TimerHandle | None = None
        self.cleanup_errors: list[str] = []
        self.logged: BaseException | None = None
        self.redo_offer: dict | None = None  # {step, message, redoable} while a failed step waits to be redone
        self.redo_from: str | None = None  # an earlier step to go back to, set by Engine.redo
        self.ran: list[str] = []  # the steps run (or restored) so far, in order

    def call(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` on the run's loop, from any thread."""
        try:
            self.loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # the loop is closed: the run is over
            log.debug("run %s: loop closed, %s dropped", self.run_id, getattr(fn, "__name__", fn))


def _resolve(future: asyncio.Future, value: Any) -> None:
    if not future.done():
        future.set_result(value)


def _fail(future: asyncio.Future | None, exc: BaseException) -> None:
    if future is not None and not future.done():
        future.set_exception(exc)


class _RunLog:
    """A run's log: the module logger (tagged with the run id) and ``<run folder>/run.log``."""

    def __init__(self, run_id: str, folder: Path) -> None:
        self.run_id = run_id
        self._handler = logging.FileHandler(folder / "run.log", encoding="utf-8")
        self._handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        self._file = logging.Logger(f"{__name__}.run.{run_id}", logging.DEBUG)  # outside the hierarchy
        self._file.propagate = False
        self._file.addHandler(self._handler)

    def log(self, level: int, msg: str, *args: Any, exc_info: Any = None, file_only: bool = False) -> None:
        self._file.log(level, msg, *args, exc_info=exc_info)
        if not file_only:
            log.log(level, "run %s: " + msg, self.run_id, *args, exc_info=exc_info)

    def debug(self, msg: str, *args: Any) -> None:
        self.log(logging.DEBUG, msg, *args)

    def info(self, msg: str, *args: Any) -> None:
        self.log(logging.INFO, msg, *args)

    def warning(self, msg: str, *args: Any) -> None:
        self.log(logging.WARNING, msg, *args)

    def error(self, msg: str, *args: Any) -> None:
        self.log(logging.ERROR, msg, *args)

    def exception(self, msg: str, *args: Any) -> None:
        self.log(logging.ERROR, msg, *args, exc_info=True)

    def close(self) -> None:
        self._file.removeHandler(self._handler)
        self._handler.close()


# --- the step's view ---------------------------------------------------------------------

class StepContext:
    """Made by the engine for one execution of one step.

    Use it on the engine's loop; ``emit`` and ``progress`` may also be called from a worker
    thread (e.g. a solver's progress callback under ``asyncio.to_thread``).
    """

    def __init__(self, *, engine: "Engine", control: _Control, run_id: str, step: str, config: dict,
                 outputs: dict[str, dict], devices: Any, folder: Path, store: RunStore, attempt: int,
                 title: str | None = None) -> None:
        self.run_id, self.step, self.config, self.outputs = run_id, step, config, outputs
        self.title = title or step  # the step's title, for messages a person reads (never its internal name)
        self.devices, self.folder, self.store, self.attempt = devices, folder, store, attempt
        self.log = control.log
        self._engine, self._control = engine, control

    async def checkpoint(self) -> None:
        """A safe point: Aborted if an abort was requested; if a pause was, wait here until resumed."""
        await self._engine._checkpoint(self._control, f"paused by request during {self.title}")

    async def operator(self, prompt: str, *, guidance: Callable[[], Awaitable[dict]] | None = None,
                       interval_s: float = 0.5, schema: dict | None = None, kind: str | None = None,
                       camera: str | None = None, accept: Callable[[dict], str | None] | None = None,
                       requirements: Callable[[], dict] | None = None) -> dict:
        """Ask the operator and wait for ``Engine.confirm(run_id, step, inputs)``; returns the inputs.

        While waiting, ``guidance()`` is awaited every ``interval_s`` and its result emitted as a
        ``guidance`` event (an exception becomes a ``warning`` event). ``schema`` (a JSON Schema
        subset: type, properties, required, enum, minimum, maximum, additionalProperties) is
        shown to the UI and checked by ``confirm``. ``kind`` (what is asked, e.g.
        ``place_accelerometer_turntable``) and ``camera`` go into the prompt event for a UI or a
        simulated technician that must not parse the prompt's words. ``accept(inputs)`` is what the
        step would refuse: it returns the reason (``confirm`` then raises ConfirmRefused with it and
        the prompt keeps waiting) or None; it is called from the confirming thread, so it may only
        read plain values. ``requirements()`` gives what the UI shows beside the confirm button
        (``Engine.prompt_status``). A pause suspends the prompt (and guidance) and asks again after
        the resume; an abort raises Aborted.
        """
        engine, c = self._engine, self._control
        while True:
            await self.checkpoint()
            with c.lock:
                if c.abort_requested:
                    raise Aborted("abort requested")
                if self.step in c.prompts:
                    raise RuntimeError(f"step {self.step} is already waiting for the operator")
                prompt_ = _Prompt(c.loop.create_future(), schema, accept=accept, requirements=requirements)
                c.prompts[self.step] = prompt_
            guide: asyncio.Task | None = None
            try:
                engine._transition(c, RunState.waiting_for_operator, prompt)
                self.emit("operator_prompt", prompt=prompt, schema=schema,
                          **{k: v for k, v in (("kind", kind), ("camera", camera)) if v is not None})
                if guidance is not None:
                    guide = asyncio.create_task(self._guide(guidance, interval_s), name=f"{self.run_id}:guidance")
                answer = await prompt_.future
            finally:
                with c.lock:
                    c.prompts.pop(self.step, None)
                if guide is not None:
                    guide.cancel()
                    with suppress(asyncio.CancelledError):
                        await guide
            if answer is _PAUSE:
                continue  # the checkpoint at the top pauses; then ask again
            self.emit("operator_confirmed", inputs=answer)
            engine._transition(c, RunState.running, None)
            return answer

    async def _guide(self, guidance: Callable[[], Awaitable[dict]], interval_s: float) -> None:
        loop = asyncio.get_running_loop()
        while True:
            started = loop.time()
            try:
                data = await guidance()
                # flat, like a step's own ctx.emit("guidance", **values); a non-dict goes under "data"
                self.emit("guidance", **({**data, "step": self.step} if isinstance(data, dict) else {"data": data}))
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # guidance is advice: never fatal
                self.log.log(logging.WARNING, "guidance failed: %r", exc, file_only=True)
                self.emit("warning", message=f"guidance: {type(exc).__name__}: {exc}")
            await asyncio.sleep(max(0.0, interval_s - (loop.time() - started)))

    def emit(self, type: str, **payload: Any) -> None:
        """Append an event (``step`` is added unless given) and hand it to the subscribers."""
        payload.setdefault("step", self.step)
        self._engine._emit(self._control, type, payload)

    def progress(self, done: int, total: int, message: str = "") -> None:
        self.emit("progress", done=done, total=total, message=message)


# --- live events -------------------------------------------------------------------------

class Subscription(AsyncIterator[EventRecord]):
    """Live events of one run (or of all runs): ``async for event in engine.subscribe(run_id)``.

    A bounded buffer per subscriber: the engine never waits for it. When it is full the oldest
    event is dropped, and the next one read is a ``lagged`` marker (seq 0, payload
    {"dropped": n}); read ``store.events(run_id, after=last seq seen)`` to catch up. A
    subscription to one run ends after that run's terminal ``state`` event. Close it with
    ``close()`` (or ``async with``); a dropped, unreferenced subscription is forgotten.
    """

    def __init__(self, engine: "Engine", run_id: str | None, maxsize: int, history: list[EventRecord],
                 floor: int) -> None:
        self.run_id = run_id
        self._engine = engine
        self._maxsize = max(1, maxsize)
        self._lock = threading.Lock()
        self._history = deque(history)
        self._floor = history[-1].seq if history else floor  # live events at or below it were replayed
        self._buffer: deque[EventRecord] = deque()
        self._dropped = 0
        self._waiter: asyncio.Future | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False
        self._ended = False

    def _push(self, event: EventRecord) -> None:  # any thread
        if self.run_id is not None and event.run_id != self.run_id:
            return
        with self._lock:
            if self._closed:
                return
            if len(self._buffer) >= self._maxsize:
                self._buffer.popleft()
                self._dropped += 1
            self._buffer.append(event)
            waiter, loop, self._waiter = self._waiter, self._loop, None
        if waiter is not None and loop is not None:
            with suppress(RuntimeError):
                loop.call_soon_threadsafe(_resolve, waiter, None)

    def __aiter__(self) -> "Subscription":
        return self

    async def __anext__(self) -> EventRecord:
        while True:
            with self._lock:
                event = self._next_locked()
                if event is None:
                    if self._closed or self._ended:
                        raise StopAsyncIteration
                    self._loop = asyncio.get_running_loop()
                    self._waiter = waiter = self._loop.create_future()
            if event is not None:
                if self.run_id is not None and ends_run(event):
                    self._ended = True
                    self.close()
                return event
            await waiter

    def _next_locked(self) -> EventRecord | None:
        if self._history:
            return self._history.popleft()
        if self._dropped:
            n, self._dropped = self._dropped, 0
            run_id = self._buffer[0].run_id if self._buffer else (self.run_id or "")
            return EventRecord(run_id=run_id, seq=0, time=utcnow(), type="lagged", payload={"dropped": n})
        while self._buffer:
            event = self._buffer.popleft()
            if self.run_id is None or event.seq > self._floor:
                return event
        return None

    def close(self) -> None:
        with self._lock:
            self._closed = True
            waiter, loop, self._waiter = self._waiter, self._loop, None
        self._engine._unsubscribe(self)
        if waiter is not None and loop is not None:
            with suppress(RuntimeError):
                loop.call_soon_threadsafe(_resolve, waiter, None)

    async def aclose(self) -> None:
        self.close()

    async def __aenter__(self) -> "Subscription":
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()


_TERMINAL_VALUES = {s.value for s in TERMINAL}


def ends_run(event: EventRecord) -> bool:
    """Whether ``event`` is its run's terminal ``state`` event (the last a run emits)."""
    return event.type == "state" and event.payload.get("state") in _TERMINAL_VALUES


# --- the engine ----------------------------------------------------------------------------

class Engine:
    """Runs sequences of steps against a run store; one engine may execute several runs at once.

    ``sequence(config)`` gives the steps of a run; ``devices(config)`` an async context manager
    whose value is handed to steps as ``ctx.devices``; ``cleanup(devices)`` is awaited after the
    steps whatever happened (bounded by ``cleanup_timeout_s``). ``abort_grace_s``: how long a
    step may run on after an abort before it is cancelled (None: never cancel it).
    """

    def __init__(self, store: RunStore, sequence: Callable[[dict], list[Step]], *,
                 devices: Callable[[dict], AbstractAsyncContextManager[Any]], runs_root: Path,
                 cleanup: Callable[[Any], Awaitable[None]] | None = None,
                 abort_grace_s: float | None = 2.0, cleanup_timeout_s: float = 60.0) -> None:
        self.store, self.sequence, self.devices = store, sequence, devices
        self.runs_root = Path(runs_root)
        self.cleanup = cleanup
        self.abort_grace_s, self.cleanup_timeout_s = abort_grace_s, cleanup_timeout_s
        self._lock = threading.Lock()
        self._emit_lock = threading.Lock()
        self._controls: dict[str, _Control] = {}
        self._subscriptions: weakref.WeakSet[Subscription] = weakref.WeakSet()

    # control, from any thread

    def active(self) -> list[str]:
        """Ids of the runs this engine is executing now."""
        with self._lock:
            return list(self._controls)

    def pause(self, run_id: str) -> None:
        """Pause at the next checkpoint (no-op if already pausing, paused, aborting or finishing)."""
        c = self._control(run_id)
        with c.lock:
            if c.abort_requested or c.finishing or c.pause_future is not None:
                return
            c.pause_requested = True
            prompts = [p for p in c.prompts.values() if not p.answered]
            for p in prompts:  # a confirm after this is refused: the prompt is asked again after the resume
                p.answered = True
        c.log.info("pause requested")
        for p in prompts:
            c.call(_resolve, p.future, _PAUSE)

    def resume(self, run_id: str) -> None:
        """End a pause (or withdraw a pause not yet taken); no-op if not paused."""
        c = self._control(run_id)
        with c.lock:
            c.pause_requested = False
            future = c.pause_future
        if future is not None:
            c.log.info("resume requested")
            c.call(_resolve, future, None)

    def abort(self, run_id: str) -> None:
        """Abort: Aborted at the next checkpoint, at once if paused or waiting for the operator.

        A run not executing here that is queued or interrupted is aborted in the store; a
        finished one is left alone; any other raises ValueError.
        """
        with self._lock:
            c = self._controls.get(run_id)
        if c is None:
            self._abort_idle(run_id)
            return
        with c.lock:
            if c.abort_requested or c.finishing:
                return
            c.abort_requested = True
            c.pause_requested = False
        c.log.info("abort requested")
        c.call(self._on_abort, c)

    def redo(self, run_id: str, step: str | None = None) -> str:
        """Redo the step whose failure paused the run (RedoOffered), or, with ``step``, an earlier step
        of the run (e.g. the free frames after the solver refused them): the run goes on from that
        step, and the steps after it run again. Returns the step's name. ValueError if no redo is on
        offer or ``step`` is not the failed step nor one that ran before it."""
        c = self._control(run_id)
        with c.lock:
            offer = c.redo_offer
            future = c.pause_future
            if offer is None or future is None:
                raise ValueError(f"run {run_id}: no step is waiting to be redone")
            allowed = offer.get("redoable", [offer["step"]])
            target = offer["step"] if step is None else step
            if target not in allowed:
                raise ValueError(f"run {run_id}: {target!r} cannot be redone now; the steps that can are {allowed}")
            c.redo_from = None if target == offer["step"] else target
            c.pause_requested = False
        c.log.info("redo of %s requested", target)
        c.call(_resolve, future, None)
        return target

    def redo_offer(self, run_id: str) -> dict | None:
        """{step, message} of the failed step waiting to be redone, or None."""
        with self._lock:
            c = self._controls.get(run_id)
        if c is None:
            return None
        with c.lock:
            return None if c.redo_offer is None else dict(c.redo_offer)

    def prompt_status(self, run_id: str, step: str) -> dict | None:
        """What the waiting prompt of ``step`` requires and whether a plain confirm ({}) would be
        accepted now: ``{"confirm_allowed": bool, "confirm_refusal": str | None, **requirements()}``;
        None if ``step`` is not waiting."""
        with self._lock:
            c = self._controls.get(run_id)
        if c is None:
            return None
        with c.lock:
            prompt = c.prompts.get(step)
            if prompt is None or prompt.answered:
                return None
            accept, requirements = prompt.accept, prompt.requirements
        out: dict[str, Any] = {}
        if requirements is not None:
            try:
                out.update(requirements())
            except Exception as exc:  # noqa: BLE001 - advice for the UI: never fatal
                out["requirements_error"] = f"{type(exc).__name__}: {exc}"
        refusal = None
        if accept is not None:
            try:
                refusal = accept({})
            except Exception as exc:  # noqa: BLE001
                refusal = f"{type(exc).__name__}: {exc}"
        return {**out, "confirm_allowed": refusal is None, "confirm_refusal": refusal}

    def confirm(self, run_id: str, step: str, inputs: dict) -> None:
        """Answer the operator prompt of ``step``; ValueError if it is not waiting or the inputs do not
        fit, ConfirmRefused (a ValueError) if the step would refuse them."""
        c = self._control(run_id)
        try:
            inputs = json.loads(dumps(inputs))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"inputs are not JSON: {exc}") from None
        with c.lock:
            if c.abort_requested:
                raise ValueError(f"run {run_id} is aborting")
            prompt = c.prompts.get(step)
            if prompt is None or prompt.answered or prompt.future.done():
                raise ValueError(f"run {run_id}: step {step!r} is not waiting for the operator")
            _check_inputs(prompt.schema, inputs)
            refusal = prompt.accept(inputs) if prompt.accept is not None else None
            if refusal is not None:
                raise ConfirmRefused(refusal)
            prompt.answered = True
        c.log.info("operator confirmed %s", step)
        c.call(_resolve, prompt.future, inputs)

    def subscribe(self, run_id: str | None = None, *, after: int | None = None,
                  maxsize: int = 1000) -> Subscription:
        """Live events of ``run_id`` (all runs if None). With ``after`` (one run only), the stored
        events after that seq are replayed first, without gaps or repeats (SSE's Last-Event-ID)."""
        if after is not None and run_id is None:
            raise ValueError("after= needs a run_id")
        sub = Subscription(self, run_id, maxsize, [], after or 0)
        with self._lock:
            self._subscriptions.add(sub)  # first, so nothing falls between the replay and the live events
        if after is not None:
            history: list[EventRecord] = []
            while batch := self.store.events(run_id, after=history[-1].seq if history else after):
                history += batch
            with sub._lock:
                sub._history = deque(history)
                sub._floor = history[-1].seq if history else after
        return sub

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subscriptions.discard(sub)

    def _control(self, run_id: str) -> _Control:
        with self._lock:
            c = self._controls.get(run_id)
        if c is None:
            raise ValueError(f"run {run_id} is not executing in this engine")
        return c

    def _abort_idle(self, run_id: str) -> None:
        record = self.store.get_run(run_id)
        if record.state in TERMINAL:
            return
        if record.state not in (RunState.queued, RunState.interrupted):
            raise ValueError(f"run {run_id} is {record.state.value} but not executing in this engine")
        message = "aborted before it started" if record.state is RunState.queued else "aborted after an interruption"
        self.store.set_state(run_id, RunState.aborted, message)
        self._emit(None, "state", {"state": RunState.aborted.value, "message": message}, run_id=run_id)

    # loop-side handlers

    def _on_abort(self, c: _Control) -> None:
        if c.finishing:
            return
        if c.state not in (RunState.aborting, *TERMINAL) and RunState.aborting in ALLOWED[c.state]:
            self._set_state(c, RunState.aborting, "abort requested")
        _fail(c.pause_future, Aborted("abort requested"))
        for prompt in c.prompts.values():
            _fail(prompt.future, Aborted("abort requested"))
        if self.abort_grace_s is not None:
            c.abort_timer = c.loop.call_later(self.abort_grace_s, self._hard_abort, c)

    def _hard_abort(self, c: _Control) -> None:
        task = c.step_task
        if task is not None and not task.done():
            c.hard_aborted = True
            message = f"no checkpoint within {self.abort_grace_s} s of the abort: the step is cancelled"
            c.log.warning("%s", message)
            self._emit(c, "warning", {"step": c.step_name, "message": message})
            task.cancel()

    # state and events (loop side)

    def _set_state(self, c: _Control, state: RunState, message: str | None) -> None:
        self.store.set_state(c.run_id, state, message)
        c.state = state
        c.log.info("state %s%s", state.value, f" ({message})" if message else "")
        self._emit(c, "state", {"state": state.value, "message": message})

    def _transition(self, c: _Control, state: RunState, message: str | None) -> None:
        """A state change on the way of a live run: Aborted instead, if an abort was requested."""
        with c.lock:
            if c.abort_requested:
                raise Aborted("abort requested")
        if c.state is not state:
            self._set_state(c, state, message)

    def _emit(self, c: _Control | None, type: str, payload: dict, *, run_id: str | None = None) -> EventRecord:
        run_id = c.run_id if c is not None else run_id
        assert run_id is not None
        payload = json.loads(dumps(payload))  # subscribers see what the store holds
        with self._emit_lock:  # subscribers get each run's events in seq order, whichever thread emits
            time = utcnow()
            seq = self.store.append_event(run_id, type, payload, time=time)
            event = EventRecord(run_id=run_id, seq=seq, time=time, type=type, payload=payload)
            with self._lock:
                subscribers = list(self._subscriptions)
            for sub in subscribers:
                sub._push(event)
        if c is not None:
            c.log.log(logging.INFO, "event %d %s %s", seq, type, dumps(payload), file_only=True)
        return event

    # checkpoints and pauses (loop side)

    async def _checkpoint(self, c: _Control, message: str) -> None:
        with c.lock:
            if c.abort_requested:
                raise Aborted("abort requested")
            if not c.pause_requested:
                return
        await self._pause_wait(c, message)

    async def _pause_wait(self, c: _Control, message: str) -> None:
        """Paused until resume (then running again) or abort (Aborted)."""
        with c.lock:
            if c.abort_requested:
                raise Aborted("abort requested")
            c.pause_requested = False
            c.pause_future = future = c.loop.create_future()
        try:
            self._transition(c, RunState.paused, message)
            await future
            self._transition(c, RunState.running, None)
        finally:
            with c.lock:
                c.pause_future = None

    # running

    def folder_of(self, record: RunRecord) -> Path:
        """A run's folder: the one its config names (``folder``), else ``<runs_root>/<run id>``."""
        named = (record.config or {}).get("folder")
        return Path(named) if named else self.runs_root / record.id

    async def run(self, run_id: str) -> RunState:
        """Run or resume a run (queued, interrupted or paused) to its end; returns the final state.

        A run already finished is left alone (its state is returned). TransitionError if the
        store says it is running elsewhere; RuntimeError if this engine is executing it already.
        Cancelling the task leaves the run interrupted (after the cleanup) and re-raises.
        """
        record = self.store.get_run(run_id)
        if record.state in TERMINAL:
            log.info("run %s is %s already: nothing to do", run_id, record.state.value)
            return record.state
        folder = self.folder_of(record)
        folder.mkdir(parents=True, exist_ok=True)
        runlog = _RunLog(run_id, folder)
        c = _Control(run_id, asyncio.get_running_loop(), runlog)
        with self._lock:
            if run_id in self._controls:
                runlog.close()
                raise RuntimeError(f"run {run_id} is executing in this engine already")
            self._controls[run_id] = c
        try:
            return await self._run(c, folder)
        finally:
            if c.abort_timer is not None:
                c.abort_timer.cancel()
            with self._lock:
                self._controls.pop(run_id, None)
            runlog.close()

    async def _run(self, c: _Control, folder: Path) -> RunState:
        record = self.store.get_run(c.run_id)  # again: it may have been aborted meanwhile
        c.state = record.state
        if record.state in TERMINAL:
            return record.state
        if record.state not in (RunState.queued, RunState.interrupted, RunState.paused):
            raise TransitionError(c.run_id, record.state, RunState.running)  # someone else is running it
        c.log.info("%s run (state %s, station %s)", "resuming" if record.state is not RunState.queued else "starting",
                   record.state.value, record.station)
        try:
            self._transition(c, RunState.running, None)
        except TransitionError:  # aborted in the store meanwhile (Engine.abort from another thread)
            record = self.store.get_run(c.run_id)
            if record.state in TERMINAL:
                return record.state
            raise
        except Aborted:
            if c.state in (RunState.queued, RunState.interrupted):
                self._set_state(c, RunState.aborted, "aborted before it started")
                return RunState.aborted
            self._set_state(c, RunState.aborting, "abort requested")
            return self._finish(c, RunState.aborted, "aborted")
        # from here on the run is ours: it ends done, aborted, failed or (cancelled) interrupted
        try:
            steps = self.sequence(record.config)
            names = [s.name for s in steps]
            if len(set(names)) != len(names):
                raise ValueError(f"step names are not unique: {names}")
            await self._with_devices(c, record.config, steps, folder)
        except Aborted as exc:
            return self._finish(c, RunState.aborted, _with_cleanup_errors(c, str(exc) or "aborted"),
                                failed_if_cleanup_failed=True)
        except StepFailed as exc:
            return self._finish(c, RunState.failed, _with_cleanup_errors(c, str(exc) or "step failed"))
        except Exception as exc:
            if exc is not c.logged:  # a step's exception is logged with its traceback already
                c.log.exception("run failed")
            return self._finish(c, RunState.failed, _with_cleanup_errors(c, f"{type(exc).__name__}: {exc}"))
        except BaseException as exc:  # cancelled (process shutting down), KeyboardInterrupt
            c.log.warning("run interrupted (%s)", type(exc).__name__)
            if c.state not in (RunState.queued, RunState.interrupted, *TERMINAL):
                self._finish(c, RunState.interrupted, _with_cleanup_errors(c, "interrupted: the engine was stopped"))
            raise
        return self._finish(c, RunState.done, _with_cleanup_errors(c, None), failed_if_cleanup_failed=True)

    async def _with_devices(self, c: _Control, config: dict, steps: list[Step], folder: Path) -> None:
        """Open the devices, run the steps, then always clean up and close the devices."""
        try:
            cm = self.devices(config)
            devices = await cm.__aenter__()
        except Exception as exc:
            raise StepFailed(f"could not open the devices: {type(exc).__name__}: {exc}") from exc
        exc_info: tuple[Any, Any, Any] = (None, None, None)
        try:
            try:
                await self._steps(c, steps, devices, config, folder)
            finally:
                with c.lock:
                    c.finishing = True
                await self._cleanup(c, devices)
        except BaseException as exc:
            exc_info = (type(exc), exc, exc.__traceback__)
            raise
        finally:
            try:
                await cm.__aexit__(*exc_info)
            except Exception as exc:
                c.log.exception("closing the devices failed")
                c.cleanup_errors.append(f"closing the devices failed: {type(exc).__name__}: {exc}")

    async def _cleanup(self, c: _Control, devices: Any) -> None:
        if self.cleanup is None:
            return
        try:
            async with asyncio.timeout(self.cleanup_timeout_s):
                await self.cleanup(devices)
            c.log.info("cleanup done")
        except Exception as exc:
            c.log.exception("cleanup failed")
            what = (f"no answer within {self.cleanup_timeout_s} s" if isinstance(exc, TimeoutError)
                    else f"{type(exc).__name__}: {exc}")
            c.cleanup_errors.append(f"cleanup failed: {what}")

    async def _steps(self, c: _Control, steps: list[Step], devices: Any, config: dict, folder: Path) -> None:
        outputs = self.store.step_outputs(c.run_id)
        finished = {s.name: s.state for s in self.store.steps(c.run_id) if s.state in ("done", "skipped")}
        try:
            i = 0
            while i < len(steps):
                step = steps[i]
                i += 1
                if step.name in finished:
                    c.log.info("step %s was %s before: not run again", step.name, finished[step.name])
                    self._emit(c, "step_restored", {"step": step.name, "state": finished[step.name]})
                    if finished[step.name] == "done":
                        c.ran.append(step.name)
                    continue
                if step.name not in c.ran:
                    c.ran.append(step.name)
                try:
                    outputs[step.name] = await self._one_step(c, step, devices, config, dict(outputs), folder)
                except _RedoFrom as back:  # the steps from ``back.step`` on run again
                    i = next(n for n, s in enumerate(steps) if s.name == back.step)
                    for s in steps[i:]:
                        outputs.pop(s.name, None)
                        finished.pop(s.name, None)
                    c.ran = c.ran[:c.ran.index(back.step)]
                    c.log.info("going back to step %s", back.step)
            with c.lock:  # an abort that came during the last step still counts; one after this does not
                if not c.abort_requested:
                    c.finishing = True
                    return
            raise Aborted("abort requested")
        except Aborted:
            self._enter_aborting(c)  # before the cleanup, so the UI sees it at once
            raise

    async def _one_step(self, c: _Control, step: Step, devices: Any, config: dict, outputs: dict[str, dict],
                        folder: Path) -> dict:
        """Run one step to completion, through pauses it asks for; returns its outputs as stored."""
        while True:
            await self._checkpoint(c, f"paused by request before {getattr(step, 'title', step.name)}")
            self.store.start_step(c.run_id, step.name)
            attempt = next((s.attempts for s in self.store.steps(c.run_id) if s.name == step.name), 1)
            title = getattr(step, "title", step.name)
            c.log.info("step %s started (attempt %d)", step.name, attempt)
            self._emit(c, "step_started", {"step": step.name, "title": title, "operator": bool(step.operator),
                                           "attempt": attempt})
            ctx = StepContext(engine=self, control=c, run_id=c.run_id, step=step.name, config=config,
                              outputs=outputs, devices=devices, folder=folder, store=self.store, attempt=attempt,
                              title=title)
            try:
                result = await self._execute(c, step, ctx)
                if result is None:
                    result = {}
                if not isinstance(result, dict):
                    raise TypeError(f"step {step.name} returned {type(result).__name__}, not a dict")
                result = json.loads(dumps(result))
            except PauseRequested as exc:
                with c.lock:
                    aborting = c.abort_requested
                if aborting:
                    self._step_failed(c, step, "aborted")
                    raise Aborted("abort requested") from exc
                message = str(exc) or f"{step.name} asked for a pause"
                redo = isinstance(exc, RedoOffered)
                if redo:  # failed for want of data: recorded so, and offered again
                    self._step_failed(c, step, message)
                    redoable = [*[n for n in c.ran if n != step.name], step.name]
                    with c.lock:
                        c.redo_offer = {"step": step.name, "message": message, "redoable": redoable}
                    self._emit(c, "redo_offered", {"step": step.name, "message": message, "redoable": redoable})
                    message = f"{title} failed: {message}. Redo the step when ready (nothing taken before is lost)"
                else:
                    c.log.warning("step %s asks for a pause: %s", step.name, exc)
                try:
                    await self._pause_wait(c, message)
                except Aborted:
                    if not redo:  # a step waiting for its redo is recorded failed with its reason already
                        self._step_failed(c, step, "aborted")
                    raise
                finally:
                    with c.lock:
                        c.redo_offer = None
                        back, c.redo_from = c.redo_from, None
                if back is not None:
                    raise _RedoFrom(back)
                continue  # re-run the step from its start
            except Aborted:
                self._step_failed(c, step, "aborted")
                raise
            except Exception as exc:  # (a cancellation passes: the step stays 'running', as after a crash)
                with c.lock:
                    aborting = c.abort_requested
                if aborting:  # failing because it was aborted, most likely: the run is aborted
                    c.log.warning("step %s raised after the abort: %r", step.name, exc)
                    self._step_failed(c, step, f"aborted ({type(exc).__name__}: {exc})")
                    raise Aborted("abort requested") from exc
                message = str(exc) if isinstance(exc, StepFailed) else f"{type(exc).__name__}: {exc}"
                if not isinstance(exc, StepFailed):
                    c.log.exception("step %s raised", step.name)
                    c.logged = exc
                self._step_failed(c, step, message)
                raise
            self.store.finish_step(c.run_id, step.name, result)
            c.log.info("step %s finished", step.name)
            self._emit(c, "step_finished", {"step": step.name, "outputs": result})
            return result

    async def _execute(self, c: _Control, step: Step, ctx: StepContext) -> Any:
        """The step as its own task, so an abort can cancel it when it reaches no checkpoint."""
        task = asyncio.create_task(step.run(ctx), name=f"{c.run_id}:{step.name}")
        with c.lock:
            c.step_task, c.step_name, c.hard_aborted = task, step.name, False
        try:
            return await task
        except asyncio.CancelledError:
            current = asyncio.current_task()
            if c.hard_aborted and (current is None or current.cancelling() == 0):
                raise Aborted(f"aborted: {step.name} was cancelled, no checkpoint within {self.abort_grace_s} s") from None
            raise
        finally:
            with c.lock:
                c.step_task = None

    def _step_failed(self, c: _Control, step: Step, message: str) -> None:
        self.store.fail_step(c.run_id, step.name, message)
        c.log.log(logging.INFO if message.startswith("aborted") else logging.WARNING, "step %s failed: %s",
                  step.name, message)
        self._emit(c, "step_failed", {"step": step.name, "message": message})

    def _enter_aborting(self, c: _Control) -> None:
        with c.lock:
            c.abort_requested = True  # a step that raised Aborted itself: no more checkpoints pass
        if c.state is not RunState.aborting and RunState.aborting in ALLOWED[c.state]:
            self._set_state(c, RunState.aborting, "aborting")

    def _finish(self, c: _Control, state: RunState, message: str | None, *,
                failed_if_cleanup_failed: bool = False) -> RunState:
        """Write the final state (through running or aborting if the table needs it)."""
        if failed_if_cleanup_failed and c.cleanup_errors:
            state = RunState.failed
        current = c.state
        if state is current:
            return state
        if state not in ALLOWED[current]:
            via = RunState.aborting if state is RunState.aborted else RunState.running
            if via in ALLOWED[current] and state in ALLOWED[via]:
                self._set_state(c, via, message)
            elif RunState.failed in ALLOWED[current]:  # never leave a run looking active
                c.log.error("cannot end %s as %s: failed instead", current.value, state.value)
                state, message = RunState.failed, f"{message or state.value} (could not end as {state.value})"
            else:
                c.log.error("cannot end %s as %s", current.value, state.value)
                return current
        self._set_state(c, state, message)
        c.log.info("run ended: %s", state.value)
        return state


def _with_cleanup_errors(c: _Control, message: str | None) -> str | None:
    if not c.cleanup_errors:
        return message
    return "; ".join([m for m in (message, *c.cleanup_errors) if m])


# --- operator inputs -----------------------------------------------------------------------

_JSON_TYPES: dict[str, Callable[[Any], bool]] = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "null": lambda v: v is None,
}


def _check_inputs(schema: dict | None, inputs: Any) -> None:
    """ValueError if ``inputs`` do not fit the JSON Schema subset operator prompts use."""
    if not isinstance(inputs, dict):
        raise ValueError("inputs must be a JSON object")
    if schema:
        _check_value(schema, inputs, "inputs")


def _check_value(schema: dict, value: Any, where: str) -> None:
    kind = schema.get("type")
    if kind is not None:
        kinds = kind if isinstance(kind, list) else [kind]
        if not any(_JSON_TYPES.get(k, lambda v: True)(value) for k in kinds):
            raise ValueError(f"{where}: expected {' or '.join(kinds)}, got {type(value).__name__}")
    if "enum" in schema and value not in schema["enum"]:
        raise ValueError(f"{where}: {value!r} is not one of {schema['enum']}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "minimum" in schema and value < schema["minimum"]:
            raise ValueError(f"{where}: {value} is below the minimum {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            raise ValueError(f"{where}: {value} is above the maximum {schema['maximum']}")
    if isinstance(value, dict):
        properties = schema.get("properties", {})
        for key in schema.get("required", []):
            if key not in value:
                raise ValueError(f"{where}: {key!r} is required")
        for key, item in value.items():
            if key in properties:
                _check_value(properties[key], item, f"{where}.{key}")
            elif schema.get("additionalProperties") is False:
                raise ValueError(f"{where}: {key!r} is not expected")
    if isinstance(value, list) and isinstance(schema.get("items"), dict):
        for i, item in enumerate(value):
            _check_value(schema["items"], item, f"{where}[{i}]")

