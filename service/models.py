"""The API's request and response bodies (pydantic). Angles in degrees, lengths in mm, times UTC ISO 8601."""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from procedures.cpc import MAX_FRAMES_PER_CAMERA, MIN_FRAMES_PER_CAMERA, TURNTABLE_FRAMES, cpc_sequence
from procedures.store import EventRecord, FrameRecord, RunRecord, RunState, StepRecord

STEP_NAMES: tuple[str, ...] = tuple(step.name for step in cpc_sequence({"navigation": {}}))
StepName = Literal[STEP_NAMES]  # type: ignore[valid-type] - the CPC sequence's step names


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


_Finite = dict(allow_inf_nan=False, ge=-100_000, le=100_000)


class BeaconIn(_Request):
    """An LED beacon at its surveyed position in the beacon frame (turntable-centred), mm."""

    id: str = Field(min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_.-]+$")
    x_mm: float = Field(**_Finite)
    y_mm: float = Field(**_Finite)
    z_mm: float = Field(**_Finite)
    sigma_mm: float | None = Field(default=None, ge=0, le=100, description="survey 1-sigma per axis")


class NavigationConfig(_Request):
    """The paper's Section 5 check after the calibration: the body turns about Z_t and navigates
    from the LED beacons at each heading (procedures/navigation_step.py)."""

    beacons: list[BeaconIn] = Field(min_length=3, max_length=1000)
    beacon_sigma_mm: float = Field(default=0.0, ge=0, le=100, description="for beacons given without a sigma")
    headings_deg: list[float] | None = Field(default=None, min_length=1, max_length=720,
                                             description="main-axis readings (default 0, 10, ..., 350)")
    prior: Literal["turntable", "previous", "none"] = "turntable"
    prior_sigma_deg: float | None = Field(default=None, gt=0, le=180, description="1-sigma of the prior attitude "
                                          "about each body axis (default: 5 deg combined with the turntable's accuracy)")
    prior_sigma_mm: float | None = Field(default=None, gt=0, le=10000,
                                         description="1-sigma of the prior position per axis (default 50 mm)")
    result_of_run: str | None = Field(default=None, max_length=64,
                                      description="navigate with a finished run's calibration instead of this run's")


class RunConfig(_Request):
    """What a run does. Unknown keys are refused (a misspelt option must not be ignored)."""

    skip: list[StepName] = Field(default_factory=list, max_length=len(STEP_NAMES),
                                 description="steps to leave out, e.g. levelling and laser_alignment on a re-capture")
    turntable_frames_per_camera: int | None = Field(
        default=None, ge=MIN_FRAMES_PER_CAMERA, le=MAX_FRAMES_PER_CAMERA,
        description=f"turntable frames per camera (default {TURNTABLE_FRAMES})")
    note: str | None = Field(default=None, max_length=2000, description="free text kept with the run")
    free_frames: bool = Field(default=True, strict=True, description="false: hands-free, no hand-held frames; the turntable "
                              "poses come from the information planner (solver/info_planner.py)")
    navigation: NavigationConfig | None = None

    @model_validator(mode="after")
    def _has_a_result(self) -> "RunConfig":
        """A run must end with something: the solve (a calibration), or a navigation with a
        finished run's calibration. Otherwise it would end done with no result."""
        if "solve" in self.skip and (self.navigation is None or self.navigation.result_of_run is None):
            left = [n for n in STEP_NAMES if n not in self.skip and (n != "navigation" or self.navigation)]
            raise ValueError(f"leaving out 'solve' leaves the run without a result (it would do only {left or 'nothing'}); "
                             "keep 'solve', or navigate with navigation.result_of_run")
        return self


class RunCreate(_Request):
    station: str | None = Field(default=None, max_length=200,
                                description="the station's name; may be left out when the service has one station")
    config: RunConfig = Field(default_factory=RunConfig)
    scheduled_for: datetime | None = Field(default=None, description="not before this time (UTC if no zone given); "
                                           "needs the scheduler role")

    @field_validator("scheduled_for")
    @classmethod
    def _expressible_in_utc(cls, value: datetime | None) -> datetime | None:
        if value is not None and value.tzinfo is not None:
            try:
                value.astimezone(timezone.utc)
            except OverflowError:
                raise ValueError("the time is outside years 1..9999 once converted to UTC") from None
        return value


class ConfirmRequest(_Request):
    step: StepName
    inputs: dict[str, Any] = Field(default_factory=dict, description="the prompt's inputs, as its schema says "
                                   "(e.g. {'accept': true, 'reason': '...'} to accept out of tolerance)")


class RedoRequest(_Request):
    step: StepName | None = Field(default=None, description="the step to redo: by default the one that failed; an "
                                  "earlier step of the run goes back to it (the steps after it run again)")


class JogRequest(_Request):
    main_deg: float = Field(ge=-3600, le=3600, allow_inf_nan=False)
    aux_deg: float = Field(ge=-3600, le=3600, allow_inf_nan=False)
    speed_deg_s: float | None = Field(default=None, gt=0, le=1000, allow_inf_nan=False)


class QueueOrder(_Request):
    order: list[str] = Field(max_length=1000, description="every queued run of the station, in the new order")


class SimulatorAction(_Request):
    """What a technician's hands would do on a simulated station (refused on a real one)."""

    action: Literal["place_accelerometer", "turn_board", "turn_laser", "hold_board", "put_board_down",
                    "remove_board", "mount_board"]
    on: Literal["turntable", "board", "none"] | None = None
    rotation_deg: tuple[float, float, float] | None = None
    camera: str | None = Field(default=None, max_length=64)


class RunOut(RunRecord):
    """A run as the store keeps it (procedures.store.RunRecord)."""

    @classmethod
    def of(cls, r: RunRecord) -> "RunOut":
        return cls(**r.model_dump())


class PromptOut(BaseModel):
    step: str
    prompt: str
    schema_: dict[str, Any] | None = Field(default=None, alias="schema", serialization_alias="schema")
    seq: int
    kind: str | None = Field(default=None, description="what is asked, e.g. place_accelerometer_board, hold_board")
    camera: str | None = None
    confirm_allowed: bool = Field(default=True, description="whether a plain confirm ({} inputs) is accepted now; "
                                  "when false, POST confirm answers 422 with confirm_refusal")
    confirm_refusal: str | None = Field(default=None, description="why a plain confirm is refused now, and what to do")
    requirements: dict[str, Any] | None = Field(
        default=None, description="what the step requires before a confirm, e.g. for free frames: camera, frames, "
        "min_frames, target_frames, coverage_good_enough, target_met, override_allowed (confirm with "
        "{'override': true, 'reason': '...'} below the target), progress, covered_fraction")

    model_config = ConfigDict(populate_by_name=True)


class RunDetail(RunOut):
    steps: list[StepRecord]
    prompt: PromptOut | None = Field(default=None, description="the operator prompt waiting for an answer")
    redo: dict[str, Any] | None = Field(default=None, description="while paused after a step failed for want of "
                                        "data: {step, message, redoable}; POST /api/runs/{id}/redo redoes it")
    last_progress: dict[str, Any] | None = None
    files: list[str] = Field(default_factory=list, description="result files ready to download")
    export_warnings: dict[str, list[str]] = Field(
        default_factory=dict, description="per export file, what it cannot hold of the result (e.g. camchain.yaml: "
        "Kalibr's radtan model has no k3); empty when an export holds everything")


class StationOut(BaseModel):
    name: str
    simulated: bool
    cameras: list[str]
    board: dict[str, Any] = Field(description="the calibration board (DATASET.md's board object)")
    limits: dict[str, Any]
    running_run: str | None
    queued: int
    interrupted: list[str]


class Health(BaseModel):
    status: Literal["ok"]
    schema_version: int
    stations: list[str]


class WhoAmI(BaseModel):
    name: str
    role: str


class Accepted(BaseModel):
    run_id: str
    action: str
    state: RunState


class CommissionRequest(_Request):
    """What ``POST /api/stations/{station}/commission`` checks (``mfns doctor``'s options)."""

    frames: int = Field(default=10, ge=2, le=30, description="frames per camera for the frame rate and the drop count")
    move: bool = Field(default=True, strict=True, description="false: no small move of the turntable (status only)")
    setup_cameras: bool = Field(default=False, strict=True, description="also propose each camera's exposure and "
                                "gain from the board's histogram (the board must be in view)")
    write_station_file: bool = Field(default=False, strict=True, description="with setup_cameras: write the proposal "
                                     "to the station file (the previous one kept as .bak) and use it from now on")

    @model_validator(mode="after")
    def _write_needs_setup(self) -> "CommissionRequest":
        if self.write_station_file and not self.setup_cameras:
            raise ValueError("write_station_file writes camera set-up's proposal: ask for setup_cameras too")
        return self


class CommissionCheck(BaseModel):
    """One finding of the commissioning check (procedures.commissioning.Check)."""

    device: str = Field(description="turntable, accelerometer, camera x, cameras")
    check: str = Field(description="what was tried: reachable, identity, status, small move, noise, frames, ...")
    status: Literal["pass", "warn", "fail"]
    detail: str = Field(description="what was measured")
    advice: str = Field(default="", description="what to do (empty on a pass)")
    values: dict[str, Any] = Field(default_factory=dict, description="the figures measured (degrees, seconds, DN, "
                                   "bytes/s), for programs")


class CommissionReport(BaseModel):
    """A station's commissioning check, as it runs (``state`` running, ``checks`` so far) and once finished."""

    station: str
    state: Literal["running", "done", "failed", "interrupted"] = Field(
        description="done: every check ran (their verdict is in verdict); failed: the check itself could not run "
        "(error says why); interrupted: the service stopped during it")
    requested_by: str
    started: datetime
    finished: datetime | None = None
    options: CommissionRequest
    checks: list[CommissionCheck] = Field(default_factory=list)
    verdict: Literal["pass", "warn", "fail"] | None = Field(default=None, description="the worst status, once done")
    summary: dict[str, int] = Field(default_factory=dict, description="checks per status")
    camera_setup: dict[str, Any] | None = Field(default=None, description="with setup_cameras: per camera the proposed "
                                                "exposure_us and gain_db and what the board looked like, lines, written")
    error: str | None = None


__all__ = ["CommissionRequest", "CommissionCheck", "CommissionReport", "BeaconIn", "NavigationConfig", "RunConfig", "RunCreate", "ConfirmRequest", "RedoRequest", "JogRequest", "QueueOrder", "SimulatorAction", "RunOut",
           "RunDetail", "PromptOut", "StationOut", "Health", "WhoAmI", "Accepted", "EventRecord",
           "FrameRecord", "StepRecord", "STEP_NAMES"]
