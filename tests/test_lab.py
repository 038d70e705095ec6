"""The simulated lab's physics: what the accelerometer and the laser show as the board is turned."""

from __future__ import annotations

import numpy as np

from simulators.lab import G, Lab
from simulators.scene import load_scenario
from solver.frames import matrix_to_euler213


def tilt_deg(f):
    return np.degrees([np.arctan2(f[1], f[2]), np.arctan2(-f[0], np.hypot(f[1], f[2]))])


def test_levelled_turntable_surface_reads_plain_gravity():
    lab = Lab(load_scenario("paper"))
    for main in (0.0, 37.0, -120.0):
        assert np.allclose(lab.specific_force(main, 0.0), [0, 0, G])
    f = lab.specific_force(0.0, 3.0)  # the surface tilts with the auxiliary axis: Rx(3°)^T e_z
    assert np.isclose(tilt_deg(f)[0], 3.0)


def test_board_back_shows_the_boards_tilt_and_levelling_removes_it():
    lab = Lab(load_scenario("paper-misaligned"))  # C_t^w (2, -3, 4.5) deg
    lab.place_accelerometer("board")
    before = tilt_deg(lab.specific_force(0, 0))
    assert np.all(np.abs(before) > 1.0)
    # Turn the board about its own axes by what the tilt says, a few times, as a technician would.
    for _ in range(4):
        t = tilt_deg(lab.specific_force(0, 0))
        lab.turn_board([-t[0], -t[1], 0.0])
    assert np.all(np.abs(tilt_deg(lab.specific_force(0, 0))) < 1e-4)
    # Level now: Z_w parallel to Z_t; only the yaw (psi) remains.
    e = matrix_to_euler213(lab.C_t_w)
    assert abs(e[0]) < 1e-3 and abs(e[1]) < 1e-3 and abs(e[2] - 4.5) < 0.3


def trace_angle_deg(a, b):
    """Angle of the line a-b to the board's Y_w grid lines, folded into (-90, 90]."""
    angle = np.degrees(np.arctan2(b[0] - a[0], b[1] - a[1]))
    return (angle + 90.0) % 180.0 - 90.0


def test_laser_trace_runs_at_the_boards_yaw_to_the_grid():
    """Sweeping aux moves the spot along Y_t; on the board its angle to the Y_w grid lines is the yaw."""
    lab = Lab(load_scenario("paper-misaligned"))
    lab.place_accelerometer("board")
    for _ in range(4):
        f = lab.specific_force(0, 0)
        t = tilt_deg(f)
        lab.turn_board([-t[0], -t[1], 0.0])
    a, b = lab.laser_spot_w(0.0, -4.0), lab.laser_spot_w(0.0, 4.0)
    yaw = matrix_to_euler213(lab.C_t_w)[2]
    assert abs(abs(trace_angle_deg(a, b)) - abs(yaw)) < 0.05
    lab.turn_board([0.0, 0.0, -yaw], about="board")  # R3(psi) = Rz(-psi): turning by theta gives psi + theta
    a, b = lab.laser_spot_w(0.0, -4.0), lab.laser_spot_w(0.0, 4.0)
    assert abs(trace_angle_deg(a, b)) < 0.01


def test_held_board_replaces_the_fixed_one_for_that_camera_only():
    lab = Lab(load_scenario("paper"))
    fixed = lab.camera_pose("x", -90, -90)
    lab.hold_board("x", (0.1, 0.0, 0.0), (0.0, 0.0, 400.0))
    C, r = lab.camera_pose("x", -90, -90)
    assert not np.allclose(C, fixed[0])
    assert np.allclose(np.linalg.norm(r), 400.0)
    assert np.allclose(lab.camera_pose("z", 0, 0)[1], Lab(load_scenario("paper")).camera_pose("z", 0, 0)[1])
    lab.release_board("x")
    assert np.allclose(lab.camera_pose("x", -90, -90)[0], fixed[0])


def test_a_run_starts_from_the_scenarios_lab_whatever_the_last_run_left():
    sc = load_scenario("paper-misaligned")
    lab = Lab(sc)
    assert lab.reset_for_run() == []  # as the scenario starts: nothing to say
    lab.turn_board((0.5, 0.0, 0.0))  # the technician levelled it a bit
    levelled = lab.board_placement()
    x_pose = lab.camera_pose("x", 0.0, 0.0)
    lab.hold_board("x", [0.1, 0.2, 0.0], [0.0, 0.0, 400.0])  # left held in front of camera x
    lab.place_accelerometer("board")
    lab.mount_board(False)
    found = lab.reset_for_run()
    assert len(found) == 3 and "camera x" in found[0] and "accelerometer" in found[1] and "board" in found[2]
    assert lab.held == {} and lab.accelerometer_on == "turntable" and lab.board_mounted
    # camera x sees the fixed board again, never the board held before the run
    assert all(np.allclose(a, b) for a, b in zip(lab.camera_pose("x", 0.0, 0.0), x_pose))
    # the fixed board stays where the technician put it, unless the placement is asked back too
    assert all(np.allclose(a, b) for a, b in zip(lab.board_placement(), levelled))
    lab.reset_for_run(placement=True)
    assert np.allclose(lab.board_placement()[0], sc.turntable.C_t_w)
