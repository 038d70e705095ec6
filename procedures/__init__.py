"""Procedures: the engine (steps, states, checkpoints, events) and the run store it persists to.

The public names are re-exported here; ``procedures.engine`` and ``procedures.store`` hold them.
"""

from .engine import Aborted, Engine, PauseRequested, Step, StepContext, StepFailed, Subscription
from .store import (
    ACTIVE,
    ALLOWED,
    SCHEMA_VERSION,
    TERMINAL,
    DuplicateFrame,
    EventRecord,
    FrameRecord,
    RunNotFound,
    RunRecord,
    RunState,
    RunStore,
    SqliteRunStore,
    StepRecord,
    StoreError,
    TransitionError,
)

__all__ = [
    "ACTIVE", "ALLOWED", "SCHEMA_VERSION", "TERMINAL", "Aborted", "DuplicateFrame", "Engine", "EventRecord",
    "FrameRecord", "PauseRequested", "RunNotFound", "RunRecord", "RunState", "RunStore", "SqliteRunStore", "Step",
    "StepContext", "StepFailed", "StepRecord", "StoreError", "Subscription", "TransitionError",
]
