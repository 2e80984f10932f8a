"""The CAN bus expansion: written by the generator, read as UniAD reads its ``can_bus``."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from datamodules import targets
from datamodules.nuscenes_reader import DatasetFormatError, NuScenesTables
from datamodules.scene_files import can_bus_file
from datamodules.spec import BEVGrid
from datamodules.synthetic.nuscenes_writer import write_dataroot
from datamodules.synthetic.recording import generate_scene
from datamodules.synthetic.scene_types import CanPose
from datamodules.synthetic.world import SIM_HZ
from tests.datamodules.constructed import EGO_X, make_scene
from tests.untouched import untouched

GRID = BEVGrid()


def _with_can_bus(stale_after_us: int | None = None):
    """scene-0001 with CAN messages every 0.1 s: speed 5 + 2 t (x = 5 t + t^2), accel 2."""
    scene = make_scene("scene-0001", "loc-straight", 0.0)
    start, end = scene.frames[0].timestamp_us, scene.frames[-1].timestamp_us
    for utime in range(start, end + 1, 100_000):
        if stale_after_us is not None and utime > stale_after_us:
            break
        t = (utime - start) * 1e-6
        scene.can_bus.append(
            CanPose(utime, (5 * t + t * t, 0.0, 0.0), 0.0, (5 + 2 * t, 0.0, 0.0),
                    (2.0, 0.3, 0.0), (0.0, 0.0, 0.05))
        )  # fmt: skip
    return scene


def test_ego_status_comes_from_the_can_bus_at_every_sample(tmp_path):
    write_dataroot(tmp_path, "v1.0-mini", [_with_can_bus()])
    tables = NuScenesTables(tmp_path, "v1.0-mini")
    assert can_bus_file(tmp_path, "scene-0001").is_file()
    scene = tables.scene_inputs(0)
    for frame in range(len(EGO_X)):
        status = targets.sample_targets(scene, frame, GRID)["ego_status"]
        # the first sample too: the poses alone would give all zeros there
        np.testing.assert_allclose(status, [5 + 2 * 0.5 * frame, 2.0, 0.3, 0.05], atol=1e-5)


def test_stale_or_missing_can_messages_fall_back_to_the_poses(tmp_path):
    start = make_scene("scene-0001", "loc-straight", 0.0).frames[0].timestamp_us
    write_dataroot(tmp_path, "v1.0-mini", [_with_can_bus(stale_after_us=start + 500_000)])
    scene = NuScenesTables(tmp_path, "v1.0-mini").scene_inputs(0)
    assert targets.sample_targets(scene, 1, GRID)["ego_status"][0] == pytest.approx(6.0)  # CAN
    # sample 2 (t = 1 s) is 0.5 s after the last message: backward differences of the poses
    np.testing.assert_allclose(
        targets.sample_targets(scene, 2, GRID)["ego_status"], [6.5, 2.0, 0, 0], atol=1e-4
    )


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda m: m[0].pop("vel"), "message 0: missing field(s) vel"),
        (lambda m: m[1].update(accel=[1.0]), "message 1: utime must be an integer"),
        (lambda m: m[2].update(utime="soon"), "message 2: utime must be an integer"),
    ],
)
def test_a_broken_can_bus_file_names_the_file_and_the_message(tmp_path, damage, message):
    write_dataroot(tmp_path, "v1.0-mini", [_with_can_bus()])
    path = can_bus_file(tmp_path, "scene-0001")
    messages = json.loads(path.read_text())
    damage(messages)
    path.write_text(json.dumps(messages))
    with untouched(tmp_path), pytest.raises(DatasetFormatError, match=re.escape(message)) as err:
        NuScenesTables(tmp_path, "v1.0-mini").scene_inputs(0)
    assert "scene-0001_pose.json" in str(err.value)


def test_the_world_logs_the_ego_speed_acceleration_and_yaw_rate_at_the_simulation_rate():
    scene = generate_scene(0, 3, samples_per_scene=8)
    can = scene.can_bus
    assert len(can) == 8 * SIM_HZ // 2
    steps = round(SIM_HZ / 2)
    for k, frame in enumerate(scene.frames):
        message = can[k * steps]
        assert message.utime == frame.timestamp_us
        np.testing.assert_allclose(message.translation, frame.ego_translation, atol=1e-9)
        assert message.yaw == pytest.approx(frame.ego_yaw)
    dt = 1.0 / SIM_HZ
    speeds = np.array([m.velocity[0] for m in can])
    # the travelled distance is the integral of the logged speed (trapezoids at 10 Hz)
    origins = np.array([m.translation[:2] for m in can])
    travelled = np.linalg.norm(np.diff(origins, axis=0), axis=1).sum()
    assert travelled == pytest.approx(float(((speeds[1:] + speeds[:-1]) / 2).sum() * dt), rel=0.02)
    # acceleration is the next step's speed change, the lateral one speed x yaw rate
    accel = np.array([m.acceleration[0] for m in can[:-1]])
    np.testing.assert_allclose(accel, np.diff(speeds) / dt, atol=1e-9)
    for m in can:
        assert m.acceleration[1] == pytest.approx(m.velocity[0] * m.rotation_rate[2])
    # the first sample's speed is known: the scene does not start at rest in general
    assert speeds[0] > 0
