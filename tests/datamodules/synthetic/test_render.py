"""The renderer: boxes appear where the written calibration projects them, and occlude correctly."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from datamodules.rotations import quaternion_to_matrix
from datamodules.spec import CAMERA_NAMES
from datamodules.synthetic.ground import ground_texture
from datamodules.synthetic.nuscenes_writer import write_dataroot
from datamodules.synthetic.render import Renderer, _downsample, random_lighting
from datamodules.synthetic.scene_types import (
    AgentState,
    Frame,
    MapGeometry,
    Prop,
    SceneLog,
    StopLineGeometry,
)

SIZE = (128, 72)


def _agent(name: str, category: str, size, center_xy, yaw: float) -> AgentState:
    return AgentState(name, category, size, (*center_xy, size[2] / 2), yaw, (0.0, 0.0), "")


def _render(agents: list[AgentState], ego=(10.0, 5.0), ego_yaw=0.4) -> Frame:
    frame = Frame(1_000_000, (*ego, 0.0), ego_yaw, agents)
    renderer = Renderer(SIZE, ground_texture(MapGeometry(), np.random.default_rng(0)))
    frame.images = renderer.render(frame)
    return frame


def _box_corners(ann: dict) -> np.ndarray:
    w, length, h = ann["size"]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    local = signs * np.array([length / 2, w / 2, h / 2])
    return np.asarray(ann["translation"]) + local @ quaternion_to_matrix(ann["rotation"]).T


def _project_from_tables(root: Path, channel: str) -> np.ndarray:
    """Pixel coordinates of the one annotated box's corners, using only the written JSON."""
    tables = {
        n: json.loads((root / "v1.0-mini" / f"{n}.json").read_text())
        for n in ("sample_data", "calibrated_sensor", "ego_pose", "sensor", "sample_annotation")
    }
    sensor = next(s for s in tables["sensor"] if s["channel"] == channel)
    cal = next(c for c in tables["calibrated_sensor"] if c["sensor_token"] == sensor["token"])
    sd = next(s for s in tables["sample_data"] if s["calibrated_sensor_token"] == cal["token"])
    pose = next(p for p in tables["ego_pose"] if p["token"] == sd["ego_pose_token"])
    (ann,) = tables["sample_annotation"]
    p = _box_corners(ann)
    p = (p - pose["translation"]) @ quaternion_to_matrix(pose["rotation"])  # world -> ego
    p = (p - cal["translation"]) @ quaternion_to_matrix(cal["rotation"])  # ego -> camera
    uv = p @ np.asarray(cal["camera_intrinsic"]).T
    return uv[:, :2] / uv[:, 2:]


@pytest.mark.parametrize(
    ("channel", "offset"),
    [("CAM_FRONT", (12.0, 1.0)), ("CAM_BACK_LEFT", (-4.0, 9.0)), ("CAM_FRONT_RIGHT", (8.0, -7.0))],
)
def test_box_is_drawn_where_the_written_calibration_projects_it(
    tmp_path: Path, channel: str, offset
) -> None:
    ego, ego_yaw = np.array([10.0, 5.0]), 0.4
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    centre = ego + np.array([[c, -s], [s, c]]) @ np.array(offset)
    box = _agent("box", "vehicle.truck", (2.5, 6.9, 2.8), centre, 1.1)
    frame = _render([box], tuple(ego), ego_yaw)
    empty = _render([], tuple(ego), ego_yaw)
    write_dataroot(tmp_path, "v1.0-mini", [SceneLog("s", "synth-test", "", [frame], MapGeometry())])

    uv = _project_from_tables(tmp_path, channel)
    changed = (
        np.abs(frame.images[channel].astype(int) - empty.images[channel].astype(int)).max(axis=2)
        > 25
    )
    rows, cols = np.nonzero(changed)
    assert len(rows) > 20
    w, h = SIZE
    expected = [
        max(uv[:, 0].min(), 0),
        min(uv[:, 0].max(), w - 1),
        max(uv[:, 1].min(), 0),
        min(uv[:, 1].max(), h - 1),
    ]
    drawn = [cols.min(), cols.max(), rows.min(), rows.max()]
    np.testing.assert_allclose(drawn, expected, atol=1.5)
    assert (
        np.array_equal(frame.images["CAM_BACK"], empty.images["CAM_BACK"])
        or channel == "CAM_BACK_LEFT"
    )


def test_near_box_hides_the_far_box_behind_it() -> None:
    near = _agent("near", "vehicle.car", (1.95, 4.62, 1.73), (10.0, 0.0), 0.0)
    far = _agent("far", "vehicle.bus.rigid", (2.95, 11.2, 3.5), (25.0, 0.0), 0.0)
    both = _render([far, near], ego=(0.0, 0.0), ego_yaw=0.0).images["CAM_FRONT"]
    near_only = _render([near], ego=(0.0, 0.0), ego_yaw=0.0).images["CAM_FRONT"]
    far_only = _render([far], ego=(0.0, 0.0), ego_yaw=0.0).images["CAM_FRONT"]
    empty = _render([], ego=(0.0, 0.0), ego_yaw=0.0).images["CAM_FRONT"]
    near_px = np.abs(near_only.astype(int) - empty).max(axis=2) > 25
    far_px = np.abs(far_only.astype(int) - empty).max(axis=2) > 25
    overlap = near_px & far_px
    assert overlap.sum() > 30
    # where both boxes cover a pixel, the nearer one is what the camera sees (interior pixels,
    # away from supersampled edges)
    inner = (
        overlap
        & np.roll(overlap, 1, 0)
        & np.roll(overlap, -1, 0)
        & np.roll(overlap, 1, 1)
        & np.roll(overlap, -1, 1)
    )
    np.testing.assert_array_equal(both[inner], near_only[inner])
    # and the far box still shows around the near one (it is taller)
    assert (far_px & ~near_px).sum() > 10


def test_sky_above_and_ground_below_the_horizon() -> None:
    img = _render([]).images["CAM_FRONT"].astype(float)
    top, bottom = img[:5].mean(axis=(0, 1)), img[-5:].mean(axis=(0, 1))
    assert top[2] > top[0]  # bluish sky
    assert bottom[1] > bottom[2]  # grass
    # the horizon of a level camera at 1.51 m is just below the principal point (row 36)
    assert abs(np.abs(np.diff(img.mean(axis=(1, 2)))).argmax() - 35.5) < 3


def _street() -> tuple[MapGeometry, list[Frame]]:
    """A hand-made street: a road with markings, a zebra and a stop line, boxes of every paint
    (one lit brake lamp, signals, a sign), one box occluding another, one across the near plane
    of CAM_BACK, one beyond the frame edge of CAM_FRONT, one out of every view; the second frame
    lifts the ego (another camera height) and turns it."""
    road = np.array([[-60.0, -7.0], [90.0, -7.0], [90.0, 7.0], [-60.0, 7.0]])
    zebra = np.array([[30.0, -7.0], [34.0, -7.0], [34.0, 7.0], [30.0, 7.0]])
    geometry = MapGeometry(
        drivable_polygons=[road],
        lane_dividers=[np.array([[-60.0, 0.0], [90.0, 0.0]])],
        road_dividers=[np.array([[-60.0, 3.5], [90.0, 3.5]])],
        ped_crossings=[zebra],
        stop_lines=[StopLineGeometry("s", np.array([[28.0, -7.0], [28.0, 0.0]]), "STOP_SIGN")],
    )
    agents = [
        _agent("car", "vehicle.car", (1.95, 4.62, 1.73), (12.0, -1.8), 0.05),
        _agent("bus", "vehicle.bus.rigid", (2.95, 11.2, 3.5), (26.0, -1.5), 0.0),
        _agent("ped", "human.pedestrian.adult", (0.7, 0.7, 1.8), (32.0, 4.0), 1.2),
        _agent("bike", "vehicle.bicycle", (0.6, 1.8, 1.5), (-9.0, 2.0), 3.0),
        _agent("cone", "movable_object.trafficcone", (0.4, 0.4, 0.8), (6.0, 6.5), 0.0),
        _agent("barrier", "movable_object.barrier", (2.5, 0.6, 1.0), (4.0, -6.5), 1.57),
        _agent("edge", "vehicle.truck", (2.5, 6.9, 2.8), (15.0, 13.0), 0.4),
        _agent("tail", "vehicle.car", (1.9, 4.5, 1.6), (-1.5, -1.6), 0.0),
        _agent("far", "vehicle.car", (1.9, 4.5, 1.6), (0.0, 300.0), 0.0),
    ]
    agents[0].brake_lights = True
    props = [
        Prop("pole", (28.5, -7.5, 2.5), (0.2, 0.2, 5.0), np.pi),
        Prop("signal_head", (28.5, -5.0, 5.2), (0.4, 0.3, 1.0), np.pi, "red"),
        Prop("stop_sign", (27.5, -8.0, 2.2), (0.75, 0.05, 0.75), np.pi),
    ]
    return geometry, [
        Frame(0, (0.0, 0.0, 0.0), 0.0, agents, props=props),
        Frame(500_000, (1.0, 0.5, 0.3), 0.3, agents, props=props),
    ]


# sha256 of the street's two frames (six cameras each, in CAMERA_NAMES order) as the renderer
# drew them before its culling and per-camera ground tables (commit 41f91c0): the faster
# renderer draws every pixel the same
STREET_DIGESTS = {
    2: "7f81a800acb2737a9bd10543e7401e172e4c8354a13815be91fc1719340107e6",
    3: "7c9ca0c43a1ff9b8056144d6722e1b9377b2374911da8f7c9ade34514c9d5228",
}


@pytest.mark.parametrize("supersample", [2, 3])
def test_the_street_renders_as_the_reference_renderer_drew_it(supersample: int) -> None:
    geometry, frames = _street()
    rng = np.random.default_rng(7)
    texture = ground_texture(geometry, rng)
    renderer = Renderer((64, 36), texture, random_lighting(rng), supersample=supersample)
    digest = hashlib.sha256()
    for frame in frames:
        images = renderer.render(frame)
        for name in CAMERA_NAMES:
            digest.update(images[name].tobytes())
    assert digest.hexdigest() == STREET_DIGESTS[supersample]


def test_downsample_equals_the_mean_of_each_block() -> None:
    rng = np.random.default_rng(0)
    for k in (1, 2, 3):
        img = (rng.random((36 * k, 64 * k, 3)) * 255).astype(np.float32)
        expected = img.reshape(36, k, 64, k, 3).mean(axis=(1, 3))
        np.testing.assert_array_equal(_downsample(img, k), expected)
