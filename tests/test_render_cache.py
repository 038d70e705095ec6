"""The renderer keeps each camera's last scene (the light before read noise): a still scene grabbed
again is the same light with fresh noise, bit for bit what a fresh render with that noise gives, and
any change of the scene (pose, light, laser, board) renders it anew."""

from __future__ import annotations

import numpy as np

from simulators.render import Renderer
from simulators.scene import load_scenario
from simulators.station import SimulatedStation


def test_a_still_scene_is_the_same_light_with_fresh_noise_and_any_change_renders_anew():
    station = SimulatedStation(load_scenario("paper"), 1)
    C, r = station.lab.camera_pose("z", 0.0, 0.0)
    cached = station.renderer
    first = cached.render("z", C, r, np.random.default_rng(1))
    again = cached.render("z", C, r, np.random.default_rng(2))
    fresh = Renderer(station.scenario).render("z", C, r, np.random.default_rng(2))
    assert np.array_equal(again, fresh)  # what a render from nothing gives with the same noise
    noise = again.astype(float) - first.astype(float)
    assert 0 < np.std(noise) < 10  # fresh read noise, not the same frame twice
    for change in ({"exposure": 1.01}, {"board": False}, {"laser_spot_w": np.array([0.0, 0.0, 0.0])}):
        assert np.array_equal(cached.render("z", C, r, np.random.default_rng(3), **change),
                              Renderer(station.scenario).render("z", C, r, np.random.default_rng(3), **change)), change
    moved = r + np.array([0.0, 0.0, 1.0])  # a millimetre nearer: a new scene
    assert np.array_equal(cached.render("z", C, moved, np.random.default_rng(4)),
                          Renderer(station.scenario).render("z", C, moved, np.random.default_rng(4)))
