"""The world generator: determinism, nuScenes-like objects and behaviours that need perception."""

from __future__ import annotations

import numpy as np
import pytest

from datamodules.spec import COMMAND_THRESHOLD_M, PLAN_STEPS
from datamodules.synthetic.population import MEAN_SIZES
from datamodules.synthetic.recording import generate_scene
from datamodules.synthetic.scene_types import SceneLog
from datamodules.synthetic.world import ANNOTATION_RADIUS


def _ego(scene: SceneLog) -> tuple[np.ndarray, np.ndarray]:
    xy = np.array([f.ego_translation[:2] for f in scene.frames])
    return xy, np.array([f.ego_yaw for f in scene.frames])


@pytest.fixture(scope="module")
def full_scenes() -> list[SceneLog]:
    return [generate_scene(0, i) for i in range(16)]


def test_same_seed_gives_the_same_scene_and_another_seed_does_not() -> None:
    a, b, c = generate_scene(5, 1, 6), generate_scene(5, 1, 6), generate_scene(6, 1, 6)
    assert [f.ego_translation for f in a.frames] == [f.ego_translation for f in b.frames]
    assert [f.agents for f in a.frames] == [f.agents for f in b.frames]
    assert [f.ego_translation for f in a.frames] != [f.ego_translation for f in c.frames]
    assert a.name == "synth-5-0001" and c.name == "synth-6-0001"


def test_objects_have_nuscenes_mean_sizes_and_stay_near_the_ego(full_scenes) -> None:
    for scene in full_scenes[:3]:
        xy, _ = _ego(scene)
        for t, frame in enumerate(scene.frames):
            assert len(frame.agents) >= 5
            for agent in frame.agents:
                np.testing.assert_allclose(agent.size, MEAN_SIZES[agent.category], rtol=0.081)
                assert agent.center[2] == pytest.approx(agent.size[2] / 2)
                # the ego origin is the rear axle; annotation radius is from the box centre
                assert np.hypot(*(np.array(agent.center[:2]) - xy[t])) < ANNOTATION_RADIUS + 60


def test_each_instance_is_annotated_over_one_contiguous_stretch(full_scenes) -> None:
    scene = full_scenes[0]
    frames_of: dict[str, list[int]] = {}
    for t, frame in enumerate(scene.frames):
        for agent in frame.agents:
            frames_of.setdefault(agent.instance_id, []).append(t)
    for frames in frames_of.values():
        assert frames == list(range(frames[0], frames[-1] + 1))


def test_planning_commands_vary_with_turns(full_scenes) -> None:
    """UniAD's command rule on the 3 s future: a fair share of samples turn each way (most
    drive straight, as in nuScenes; 10 s scenes spend part of their time at the lines)."""
    commands = []
    for scene in full_scenes:
        xy, yaw = _ego(scene)
        for t in range(len(xy) - PLAN_STEPS):
            d = xy[t + PLAN_STEPS] - xy[t]
            lateral = -np.sin(yaw[t]) * d[0] + np.cos(yaw[t]) * d[1]  # ego left
            commands.append(
                "L"
                if lateral >= COMMAND_THRESHOLD_M
                else "R"
                if lateral <= -COMMAND_THRESHOLD_M
                else "F"
            )
    turning = np.mean([c != "F" for c in commands])
    assert 0.05 < turning < 0.5
    assert "L" in commands and "R" in commands


def _stop_causes(scene: SceneLog) -> set[str]:
    """Classes of objects right ahead of the ego while it stands (speed < 1 m/s)."""
    xy, yaw = _ego(scene)
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) * 2.0
    causes = set()
    for t in np.flatnonzero(speed < 1.0):
        fwd = np.array([np.cos(yaw[t]), np.sin(yaw[t])])
        for agent in scene.frames[t].agents:
            rel = np.array(agent.center[:2]) - xy[t]
            if 0 < rel @ fwd < 16 and abs(rel @ [-fwd[1], fwd[0]]) < 2.5:
                causes.add(agent.category.split(".")[0])
    return causes


def test_the_ego_stops_for_lead_vehicles_and_pedestrians(full_scenes) -> None:
    causes = [_stop_causes(scene) for scene in full_scenes]
    assert any("vehicle" in c for c in causes)
    assert any("human" in c for c in causes)


def test_ego_speed_changes_within_scenes(full_scenes) -> None:
    """Speeds vary between road types and within scenes (braking events, curves, turns)."""
    ranges = []
    for scene in full_scenes:
        xy, _ = _ego(scene)
        speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) * 2.0
        ranges.append(speed.max() - speed.min())
    assert np.median(ranges) > 3.0
