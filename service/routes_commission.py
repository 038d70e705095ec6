"""Commissioning a station from the service: ``mfns doctor``'s checks (procedures/commissioning.py) run on
the station's worker, for an admin.

    POST /api/stations/{station}/commission   start the check (202, the report as it starts); 409 with the
                                              reason while a run is active on the station or a check runs
    GET  /api/stations/{station}/commission   the last report: while it runs, the checks so far (poll it);
                                              then the verdict; kept on disk, so it survives a restart

Each check is pass, warn or fail with what was measured and what to do. While the check runs the
station's devices belong to it: jog, home and preview answer 409, and a run that is due stays queued until
it ends.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

from fastapi import APIRouter, Depends, Request

from drivers.station_file import StationFileError, load_station
from service import auth
from service.auth import Caller
from service.errors import ERROR_RESPONSES, ApiError
from service.models import CommissionReport, CommissionRequest
from service.routes_runs import hub_of, worker_of
from service.settings import Role
from service.worker import StationBusy

router = APIRouter(tags=["commissioning"], responses=ERROR_RESPONSES)
admin = auth.require(Role.admin)


def _station_path(request: Request, name: str) -> Path | None:
    """The station file the service was given for station ``name`` (None: not one of its files)."""
    for path in hub_of(request).settings.stations:
        try:
            if load_station(path).name == name:
                return Path(path)
        except StationFileError:
            continue
    return None


@router.post("/stations/{station}/commission", status_code=202, response_model=CommissionReport,
             summary="Commission the station: every device checked without risk (admin); poll GET for the checks")
async def start_commission(station: str, request: Request, body: CommissionRequest | None = None,
                           caller: Caller = Depends(admin)) -> CommissionReport:
    w = worker_of(hub_of(request), station)
    options = (body or CommissionRequest()).model_dump()
    path = await asyncio.to_thread(_station_path, request, station) if options["write_station_file"] else None
    try:
        report = await w.call(lambda: w.start_commission(options, caller.name, path), 10.0)
    except (StationBusy, ValueError) as exc:
        raise ApiError(409, "conflict", str(exc)) from None
    return CommissionReport.model_validate(report)


@router.get("/stations/{station}/commission", response_model=CommissionReport,
            summary="The station's last commissioning report (admin); while it runs, the checks so far")
def commission_report(station: str, request: Request, _: Caller = Depends(admin)) -> CommissionReport:
    w = worker_of(hub_of(request), station)
    report = w.commission_report
    if report is None:
        raise ApiError(404, "not_found", f"station {station} has not been commissioned yet: POST "
                       f"/api/stations/{station}/commission starts the check")
    return CommissionReport.model_validate(report)


__all__ = ["router"]
