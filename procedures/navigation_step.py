"""The navigation experiment of the paper's Section 5 as an engine step.

The body turns about Z_t through a full turn (aux 0); at each heading every camera takes a
frame, the LED beacons are detected and the body's pose in the beacon frame is solved
(solver/navigation.py). As in the paper, the beacon frame is turntable-centred (origin at
O_b at the zero pose, axes parallel to the turntable's), so the truth at turntable reading Ω
is O_b = (0, 0, 0) mm and C_w^b with Euler 2-1-3 (0, 0, Ω) deg. The step reports, like the
paper's Table 5, the mean error and SD per axis over the headings that gave a pose, and
which headings were refused (fewer than three beacons, or ambiguous).

Config (``ctx.config["navigation"]``, all optional except the beacons):

* ``beacons``: a beacons.csv path (``id,x_mm,y_mm,z_mm[,sigma_mm]``; relative paths are taken
  from the run folder) or a list of ``{id, x_mm, y_mm, z_mm[, sigma_mm]}``;
* ``beacon_sigma_mm``: survey 1σ for beacons given without one (default 0);
* ``result``: the calibration result.json (default: the run folder's, from the solve step);
* ``headings_deg``: main-axis readings (default 0, 10, ..., 350);
* ``prior``: ``turntable`` (default: the reading as prior pose), ``previous`` (the last pose,
  turned by the reading's change) or ``none`` (minimal-set search at every heading);
* ``prior_sigma_deg``, ``prior_sigma_mm``: the prior's 1σ. Default: the station's figures, i.e.
  the turntable's stated accuracy (``accuracy_arcsec``) combined with the navigation defaults
  (5° and 50 mm, for a turntable whose zero is not the beacon frame's and a body not
  centred); a pose beyond the prior's gate is refused (``prior_mismatch``), never returned;
* ``centroid_sigma_px`` (default 0.05);
* ``board_removed``: the board is not in view already (else the operator is asked to take it down).

Frames are written to ``navigation/<camera>/<frame id>.png`` in the run folder and recorded
(kind ``navigation``) before they are used, so a resumed run reuses what it already took.
The per-heading poses go to ``navigation.json``. Degrees and millimetres.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from procedures.cpc import capture_frame, disk_full_pauses, guarded
from procedures.engine import Step, StepContext, StepFailed
from procedures.store import FrameRecord
from solver.beacons import detect_blobs
from solver.dataset import DatasetError, decode_png, encode_png, load_result, write_atomic
from solver.navigation import (
    PRIOR_SIGMA_DEG, PRIOR_SIGMA_MM, BeaconMap, NavigationError, NavigationRefused, Pose, Rig, error_table,
    load_beacons_csv, navigate,
)

DEFAULT_HEADINGS = [10.0 * k for k in range(36)]
AXES = ("phi_deg", "theta_deg", "psi_deg", "x_mm", "y_mm", "z_mm")


def _beacons(cfg: dict, folder: Path) -> BeaconMap:
    spec = cfg.get("beacons")
    default_sigma = float(cfg.get("beacon_sigma_mm", 0.0))
    if spec is None:
        raise StepFailed("navigation: no beacons configured (config navigation.beacons: a beacons.csv or a list)")
    try:
        if isinstance(spec, str):
            path = Path(spec) if Path(spec).is_absolute() else folder / spec
            return load_beacons_csv(path, default_sigma)
        return BeaconMap.from_arrays([[b["x_mm"], b["y_mm"], b["z_mm"]] for b in spec],
                                     [float(b.get("sigma_mm", default_sigma)) for b in spec],
                                     [b["id"] for b in spec])
    except (NavigationError, KeyError, TypeError, ValueError) as exc:
        raise StepFailed(f"navigation: beacons: {exc}") from exc


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a, dtype=float) + 180.0) % 360.0 - 180.0


def format_table(table: dict) -> str:
    """Table 5's layout: mean error and SD per axis, with the number of poses."""
    lines = [f"navigation over {table['poses']} poses ({table['refused']} headings refused)",
             f"{'':10} {'mean error':>11} {'SD':>9}"]
    for ax in AXES:
        lines.append(f"{ax:10} {table['mean'][ax]:11.4f} {table['sd'][ax]:9.4f}")
    return "\n".join(lines)


class NavigationTurn(Step):
    """Capture all cameras at headings of a full turn about Z_t and navigate from the beacons."""

    name, title = "navigation", "Navigation over a full turn about Z_t (paper Section 5)"

    async def run(self, ctx: StepContext) -> dict[str, Any]:
        cfg = dict(ctx.config.get("navigation") or {})
        beacons = _beacons(cfg, ctx.folder)
        result_path = Path(cfg.get("result") or ctx.folder / "result.json")
        try:
            result = load_result(result_path)
        except DatasetError as exc:
            raise StepFailed(f"navigation needs a calibration result: {exc}") from exc
        headings = [float(h) for h in cfg.get("headings_deg", DEFAULT_HEADINGS)]
        prior_mode = cfg.get("prior", "turntable")
        if prior_mode not in ("turntable", "previous", "none"):
            raise StepFailed(f"navigation: prior must be turntable, previous or none, not {prior_mode!r}")
        centroid_sigma = float(cfg.get("centroid_sigma_px", 0.05))
        sigma_deg, sigma_mm = self._prior_sigma(ctx, cfg)
        cameras = [c for c in ctx.devices.cameras if c in result.cameras]
        if not cameras:
            raise StepFailed(f"navigation: no camera of the station is in {result_path.name} "
                             f"({sorted(result.cameras)})")
        done = {f.frame_id: f for f in ctx.store.frames(ctx.run_id) if f.kind == "navigation"}
        if not done and not cfg.get("board_removed"):
            # the board's white squares are bright blobs too: in view, they would be matched as beacons
            await ctx.operator("Take the calibration board down (to the detector its white squares look like LED "
                               "beacons) and light the beacons. Confirm when done.", kind="remove_board")
        rows: list[dict] = []
        rig: Rig | None = None
        previous: Pose | None = None
        previous_main = 0.0
        for n, heading in enumerate(headings):
            await ctx.checkpoint()
            await guarded("turntable", ctx.devices.turntable.move_to(heading, 0.0))
            main, aux = await guarded("turntable", ctx.devices.turntable.read_position())
            blobs, sizes = {}, {}
            for cid in cameras:
                image = await self._frame(ctx, done, f"nav-{n:03d}-{cid}", cid, (main, aux))
                sizes[cid] = (image.shape[1], image.shape[0])
                blobs[cid] = np.array([b.uv for b in detect_blobs(image)]).reshape(-1, 2)
            if rig is None:
                full = Rig.from_result(result, sizes)
                rig = Rig({c: full.cameras[c] for c in cameras})
            prior = None
            if prior_mode == "turntable":
                prior = Pose.from_euler([0.0, 0.0, main], [0.0, 0.0, 0.0])
            elif prior_mode == "previous" and previous is not None:
                # the last pose turned about Z_t by the reading's change (C_w^b = Rz(Ω) for the zero pose)
                turn = Pose.from_euler([0.0, 0.0, main - previous_main], [0.0, 0.0, 0.0]).C_w_b
                prior = Pose(previous.C_w_b @ turn, previous.r_wb_w)
            row: dict[str, Any] = {"heading_deg": heading, "reading_deg": {"main": main, "aux": aux},
                                   "blobs": {c: int(len(v)) for c, v in blobs.items()}}
            try:
                nav = await asyncio.to_thread(navigate, blobs, rig, beacons, prior=prior,
                                              prior_sigma_deg=sigma_deg, prior_sigma_mm=sigma_mm,
                                              centroid_sigma_px=centroid_sigma, fallback_to_prior=False,
                                              nominal_euler_deg=[0.0, 0.0, main])
            except NavigationRefused as exc:
                row.update(status=exc.reason, message=str(exc))
            else:
                previous, previous_main = nav.pose, main
                err = np.r_[_wrap(np.asarray(nav.euler_213_deg) - [0.0, 0.0, main]), nav.position_mm]
                row.update(status="ok", **{k: v for k, v in nav.to_json().items()},
                           error=dict(zip(AXES, err.tolist())))
            rows.append(row)
            ctx.emit("navigation_pose", step=self.name, **{k: row[k] for k in ("heading_deg", "status")},
                     error=row.get("error"), beacons=row.get("beacons"))
            ctx.progress(n + 1, len(headings), f"heading {heading:g}°: {row['status']}")
        posed = [r for r in rows if r["status"] == "ok"]
        table = error_table(np.array([[r["error"][a] for a in AXES] for r in posed]).reshape(-1, 6))
        summary = {"poses": len(posed), "refused": len(rows) - len(posed),
                   "mean": dict(zip(AXES, table["mean"])), "sd": dict(zip(AXES, table["sd"]))}
        write_atomic(ctx.folder / "navigation.json",
                     (json.dumps({"table": summary, "headings": rows}, indent=2, default=float) + "\n").encode())
        ctx.log.info("%s", format_table(summary))
        return {"file": "navigation.json", "headings": len(rows), **summary,
                "refusals": {r["heading_deg"]: r["status"] for r in rows if r["status"] != "ok"}}

    @staticmethod
    def _prior_sigma(ctx: StepContext, cfg: dict) -> tuple[float, float]:
        """The prior's 1σ (deg, mm): the config's, else the turntable's accuracy with the navigation defaults."""
        turntable = getattr(getattr(ctx.devices, "station", None), "turntable", None)
        accuracy_deg = float(getattr(turntable, "accuracy_arcsec", 0.0) or 0.0) / 3600.0
        try:
            sigma_deg = float(cfg.get("prior_sigma_deg", np.hypot(PRIOR_SIGMA_DEG, accuracy_deg)))
            sigma_mm = float(cfg.get("prior_sigma_mm", PRIOR_SIGMA_MM))
        except (TypeError, ValueError) as exc:
            raise StepFailed(f"navigation: prior_sigma_deg / prior_sigma_mm must be numbers: {exc}") from exc
        if not (np.isfinite(sigma_deg) and np.isfinite(sigma_mm) and sigma_deg > 0 and sigma_mm > 0):
            raise StepFailed(f"navigation: the prior's 1σ must be > 0, got {sigma_deg} deg and {sigma_mm} mm")
        return sigma_deg, sigma_mm

    @staticmethod
    async def _frame(ctx: StepContext, done: dict[str, FrameRecord], frame_id: str, camera: str,
                     reading: tuple[float, float]) -> np.ndarray:
        """The frame ``frame_id``: read back if already recorded (resume), else captured, written and recorded."""
        rec = done.get(frame_id)
        if rec is not None:
            data = (ctx.folder / rec.file).read_bytes()
            if hashlib.sha256(data).hexdigest() != rec.sha256:
                raise StepFailed(f"navigation frame {frame_id}: {rec.file} does not match its recorded sha256")
            return decode_png(data)
        frame = await capture_frame(ctx, camera)
        data = encode_png(frame.image)
        rel = f"navigation/{camera}/{frame_id}.png"
        with disk_full_pauses(ctx.folder):  # a full disk pauses the run; nothing is recorded for the frame
            write_atomic(ctx.folder / rel, data)
        ctx.store.add_frame(ctx.run_id, FrameRecord(
            frame_id=frame_id, camera=camera, kind="navigation", file=rel, sha256=hashlib.sha256(data).hexdigest(),
            reading_main_deg=reading[0], reading_aux_deg=reading[1]))
        return frame.image


__all__ = ["NavigationTurn", "format_table"]
