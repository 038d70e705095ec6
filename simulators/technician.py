"""A simulated technician who really performs what the run's guidance asks, on the simulated lab.

It follows a run's events (operator prompts, guidance, captured frames), acts through the
simulator-only control API (places the accelerometer, turns the board, holds a free board at
new poses) and answers prompts through ``confirm(step, inputs)``. It knows nothing of the
engine: the caller hands it the event stream and the confirm callable.
"""

from __future__ import annotations

import asyncio
import json
import logging
import urllib.request
from typing import Any, AsyncIterator, Callable

import numpy as np

from simulators.capture import free_board_poses
from simulators.scene import Scenario
from solver.frames import pose_to_rvec_tvec

log = logging.getLogger(__name__)

PATIENCE_UPDATES = 6
"""Guidance updates at one pose without a frame taken before the technician tries another pose."""


class SimulatedTechnician:
    def __init__(self, control_url: str, scenario: Scenario, confirm: Callable[[str, dict], None], seed: int = 1,
                 free_frames: int = 10) -> None:
        self.url, self.scenario, self.confirm = control_url.rstrip("/"), scenario, confirm
        self._rng = np.random.default_rng(seed)
        self._free_frames = free_frames
        self._guidance: dict[str, dict] = {}
        self._poses: dict[str, list] = {}
        self._free_camera: str | None = None
        self._prompts_seen: dict[str, int] = {}
        self._updates_at_pose = 0
        self.actions: list[str] = []

    # --- the simulator-only API --------------------------------------------------------------
    def _call(self, method: str, path: str, body: dict | None = None) -> Any:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=10) as r:
            return json.loads(r.read() or b"null")

    async def act(self, what: str, method: str, path: str, body: dict | None = None) -> None:
        self.actions.append(what)
        log.info("technician: %s", what)
        await asyncio.to_thread(self._call, method, path, body)

    # --- reacting to the run -----------------------------------------------------------------
    async def follow(self, events: AsyncIterator[Any]) -> None:
        """Handle events until the run ends (a terminal state event)."""
        async for ev in events:
            payload = ev.payload
            if ev.type == "guidance":
                self._guidance[payload.get("step", "")] = payload
                if payload.get("step") == "free_frames" and self._free_camera:
                    if payload.get("done"):
                        await self.act(f"put the board down (camera {self._free_camera})", "DELETE",
                                       f"/held-board/{self._free_camera}")
                        cam, self._free_camera = self._free_camera, None
                        self._confirm("free_frames", {"camera": cam})
                    else:
                        self._updates_at_pose += 1
                        if self._updates_at_pose >= PATIENCE_UPDATES:  # not taken here: try another pose
                            await self.hold_next(self._free_camera)
            elif ev.type == "operator_prompt":
                await self.on_prompt(payload["step"], payload.get("kind"), payload.get("camera"))
            elif ev.type == "frame_captured" and payload.get("kind") == "free":
                await self.hold_next(payload["camera"])
            elif ev.type == "state" and payload.get("state") in ("done", "failed", "aborted"):
                return

    async def on_prompt(self, step: str, kind: str | None, camera: str | None = None) -> None:
        """Do what the prompt's ``kind`` asks (never its words), then confirm it."""
        n = self._prompts_seen[step] = self._prompts_seen.get(step, 0) + 1
        if kind == "place_accelerometer_turntable":
            self._prompts_seen["place_accelerometer_board"] = 0
            await self.act("accelerometer on the turntable", "POST", "/accelerometer/place", {"on": "turntable"})
        elif kind == "place_accelerometer_board":
            if self._prompts_seen.get("place_accelerometer_board", 0) >= 1:
                # asked again although it lies on the board: the board is as level as the surface
                self._prompts_seen["place_accelerometer_board"] = 0
                self._confirm(step, {"accept": True, "reason": "the accelerometer is on the board; the board is "
                                                               "as level as the surface already"})
                return
            self._prompts_seen["place_accelerometer_board"] = 1
            await self.act("accelerometer on the board", "POST", "/accelerometer/place", {"on": "board"})
        elif step == "levelling":
            turn = self._guidance["levelling"]["turn_board_deg"]
            await self.act(f"turn the board by {turn} deg (levelling {n})", "POST", "/board/turn",
                           {"rotation_deg": turn, "about": "board"})
        elif step == "laser_alignment":
            turn = self._guidance["laser_alignment"]["turn_board_deg"]
            await self.act(f"turn the board by {turn} deg (laser {n})", "POST", "/board/turn",
                           {"rotation_deg": turn, "about": "board"})
        elif kind == "remove_board":
            await self.act("take the board down", "POST", "/board/mount", {"mounted": False})
        elif kind == "hold_board" and camera is not None:
            self._free_camera = camera
            self._poses[camera] = free_board_poses(self.scenario, camera, 4 * self._free_frames, self._rng)
            await self.hold_next(camera)
            return  # confirmed when the guidance says the coverage is done
        self._confirm(step, {})

    def _confirm(self, step: str, inputs: dict) -> None:
        """Answer a prompt; one that closed meanwhile (the engine moved on) is not an error for us."""
        try:
            self.confirm(step, inputs)
        except ValueError as exc:
            log.info("technician: confirm of %s not needed: %s", step, exc)

    async def hold_next(self, camera: str) -> None:
        self._updates_at_pose = 0
        poses = self._poses.get(camera)
        if poses is not None and not poses:  # out of ideas: let the step decide with what it has
            if self._free_camera == camera:
                self._free_camera = None
                await self.act(f"put the board down (camera {camera})", "DELETE", f"/held-board/{camera}")
                self._confirm("free_frames", {"camera": camera, "override": True,
                                              "reason": "the simulated technician has no new pose to offer"})
            return
        if not poses:
            return
        C_k_w, r_wk_w = poses.pop(0)
        rvec, tvec = pose_to_rvec_tvec(C_k_w, r_wk_w)
        await self.act(f"hold the board in front of camera {camera}", "POST", f"/held-board/{camera}",
                       {"rvec": rvec.tolist(), "tvec_mm": tvec.tolist()})
