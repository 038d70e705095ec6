"""The simulated lab's mutable truth: what a technician can change and what the devices then see.

Starts from a scenario (simulators/scene.py) and holds what moves during a run: the fixed
board's placement (C_t^w, r_wt^w: levelling and laser alignment turn it), the laser's mount,
where the accelerometer sits, and a board held freely in front of a camera. Pure geometry,
no I/O; the station (simulators/station.py) serves it over the devices' wire protocols.

Gravity is -Z_t: the turntable is levelled with its main axis vertical and the board hangs
above it facing down (the cameras sit on its -Z_w side). A resting accelerometer reads the
specific force +g along "up" in its own axes.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from simulators.scene import Scenario
from solver.frames import C_b_t, Mat3, Vec3, camera_pose_in_world, rotvec_to_matrix, rvec_tvec_to_pose

G = 9.80665
Placement = Literal["turntable", "board", "none"]


@dataclass
class HeldBoard:
    """A board held in front of one camera, as OpenCV's board-to-camera rvec (rad) and tvec (mm)."""

    rvec: Vec3
    tvec_mm: Vec3


@dataclass
class Lab:
    scenario: Scenario
    C_t_w: Mat3 = field(init=False)
    r_wt_w: Vec3 = field(init=False)
    laser_direction_b: Vec3 = field(init=False)
    accelerometer_on: Placement = "turntable"
    held: dict[str, HeldBoard] = field(default_factory=dict)
    board_mounted: bool = True
    """False once the technician has taken the fixed board down (for navigation from the beacons)."""

    def __post_init__(self) -> None:
        tt = self.scenario.turntable
        self.C_t_w, self.r_wt_w = tt.C_t_w.copy(), tt.r_wt_w.copy()
        d = np.asarray(self.scenario.laser.direction_b, dtype=float)
        self.laser_direction_b = d / np.linalg.norm(d)
        self._lock = threading.Lock()

    # --- what the technician does ----------------------------------------------------------
    def turn_board(self, rotation_deg: Vec3, about: Literal["board", "turntable"] = "board") -> None:
        """Turn the fixed board by a small rotation (deg) about its own axes (or the turntable's),
        about the board's centre, as a technician does when levelling or aligning it."""
        with self._lock:
            R = rotvec_to_matrix(np.radians(np.asarray(rotation_deg, dtype=float)))
            centre_w = self.scenario.board.outline_w().mean(axis=0)
            # The board moves in the lab; in board coordinates the turntable moves the other way.
            # New board axes: B' = B R (about board axes) or R_t B (about turntable axes).
            R_w = R if about == "board" else self.C_t_w @ R @ self.C_t_w.T
            # Points of the lab fixed to the turntable, in new board coordinates: p' = R_w^T (p - c) + c.
            self.C_t_w = R_w.T @ self.C_t_w
            self.r_wt_w = R_w.T @ (self.r_wt_w - centre_w) + centre_w

    def turn_laser(self, rotation_deg: Vec3) -> None:
        """Turn the laser's mount by a small rotation (deg) about the body axes."""
        with self._lock:
            self.laser_direction_b = rotvec_to_matrix(np.radians(np.asarray(rotation_deg, dtype=float))) @ self.laser_direction_b

    def mount_board(self, mounted: bool) -> None:
        """Take the fixed board down, or put it back where it was."""
        self.board_mounted = bool(mounted)

    def place_accelerometer(self, where: Placement) -> None:
        self.accelerometer_on = where

    def hold_board(self, camera_id: str, rvec: Vec3, tvec_mm: Vec3) -> None:
        self.scenario.camera(camera_id)  # raises StopIteration for an unknown camera
        self.held[camera_id] = HeldBoard(np.asarray(rvec, dtype=float), np.asarray(tvec_mm, dtype=float))

    def release_board(self, camera_id: str) -> None:
        self.held.pop(camera_id, None)

    def reset_for_run(self, placement: bool = False) -> list[str]:
        """Put the lab back to the scenario's start before a run: no board held in front of any
        camera, the accelerometer on the turntable's mounting surface, the fixed board mounted (and,
        with ``placement``, the fixed board and the laser back at the scenario's placement). Returns
        what was found otherwise, in words (empty when the lab was as the scenario starts)."""
        found = [f"a board was held in front of camera {cid}: put down" for cid in sorted(self.held)]
        self.held.clear()
        if self.accelerometer_on != "turntable":
            found.append(f"the accelerometer was on the {self.accelerometer_on}: put on the turntable's surface"
                         if self.accelerometer_on != "none" else
                         "the accelerometer was off the station: put on the turntable's surface")
            self.accelerometer_on = "turntable"
        if not self.board_mounted:
            found.append("the fixed board was taken down: mounted again")
            self.board_mounted = True
        if placement:
            tt = self.scenario.turntable
            d = np.asarray(self.scenario.laser.direction_b, dtype=float)
            with self._lock:
                self.C_t_w, self.r_wt_w = tt.C_t_w.copy(), tt.r_wt_w.copy()
                self.laser_direction_b = d / np.linalg.norm(d)
            found.append("the fixed board and the laser were put back at the scenario's placement")
        return found

    # --- what the devices see ------------------------------------------------------------
    def camera_pose(self, camera_id: str, main_deg: float, aux_deg: float) -> tuple[Mat3, Vec3]:
        """Camera k's true pose (C_k^w, r_wk^w) relative to the board it sees: a held board if there is
        one, otherwise the fixed board with the body at the given true turntable angles."""
        held = self.held.get(camera_id)
        if held is not None:
            return rvec_tvec_to_pose(held.rvec, held.tvec_mm)
        tt, cam = self.scenario.turntable, self.scenario.camera(camera_id)
        with self._lock:
            return camera_pose_in_world(self.C_t_w, self.r_wt_w,
                                        C_b_t(main_deg, aux_deg, tt.kinematics, tt.axis_nonorthogonality_deg),
                                        tt.mount_height_mm, cam.C_k_b, cam.r_bk_b)

    def laser_spot_w(self, main_deg: float, aux_deg: float) -> Vec3 | None:
        """Where the laser beam meets the board plane (board frame, mm), or None if it misses."""
        tt = self.scenario.turntable
        with self._lock:
            C_b_w = self.C_t_w @ C_b_t(main_deg, aux_deg, tt.kinematics, tt.axis_nonorthogonality_deg)
            origin = self.r_wt_w + C_b_w @ (np.array([0.0, 0.0, tt.mount_height_mm])
                                            + np.asarray(self.scenario.laser.origin_b_mm, dtype=float))
            direction = C_b_w @ self.laser_direction_b
        if abs(direction[2]) < 1e-9:
            return None
        lam = -origin[2] / direction[2]
        return origin + lam * direction if lam > 0 else None

    def specific_force(self, main_deg: float, aux_deg: float) -> Vec3:
        """The accelerometer's true reading (m/s², sensor axes) where it sits now.

        On the mounting surface its axes are the body's; on the board's back they are the board's
        (X_w, Y_w, Z_w); "up" is +Z_t, so f = g C_t^x e_z. Off everything it reads as if flat.
        """
        tt = self.scenario.turntable
        up_t = np.array([0.0, 0.0, 1.0])
        if self.accelerometer_on == "turntable":
            C = C_b_t(main_deg, aux_deg, tt.kinematics, tt.axis_nonorthogonality_deg).T
            return G * (C @ up_t)
        if self.accelerometer_on == "board":
            with self._lock:
                return G * (self.C_t_w @ up_t)
        return G * up_t

    def board_placement(self) -> tuple[Mat3, Vec3]:
        with self._lock:
            return self.C_t_w.copy(), self.r_wt_w.copy()
