"""Targets of the hand-built scenes (see conftest) against values worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from datamodules import map_raster, targets
from datamodules.nuscenes_reader import NuScenesTables
from datamodules.spec import (
    COMMAND_FORWARD,
    COMMAND_LEFT,
    COMMAND_RIGHT,
    DETECTION_CLASSES,
    MAP_CLASSES,
    MAP_VECTOR_CLASSES,
    BEVGrid,
)
from tests.datamodules.constructed import EGO_X, LIDAR_AHEAD, LIDAR_UP

GRID = BEVGrid(
    -32.0, 32.0, -32.0, 32.0
)  # 64 x 64 cells of 1 m; cell (i, j) centre = (-31.5 + j, -31.5 + i)


@pytest.fixture(scope="module")
def tables(dataroot) -> NuScenesTables:
    return NuScenesTables(dataroot, "v1.0-mini")


def scene_targets(tables: NuScenesTables, name: str, frame: int) -> dict[str, np.ndarray]:
    index = [s["name"] for s in tables.scenes].index(name)
    return targets.sample_targets(tables.scene_inputs(index), frame, GRID)


def test_car_box_velocity_and_label_in_lidar_frame(tables):
    t = scene_targets(tables, "scene-0001", 0)
    assert t["agent_mask"].sum() == 1  # pedestrian out of range, animal not a detection class
    # global (20, -3, 0.8) -> lidar (3, 20 - 0.94, 0.8 - 1.84); length axis along lidar +y.
    expected = [3.0, 20.0 - LIDAR_AHEAD, 0.8 - LIDAR_UP, 2.0, 4.5, 1.6, np.pi / 2, 0.0, 4.0]
    np.testing.assert_allclose(t["gt_boxes"][0], expected, atol=1e-5)
    assert t["gt_labels"][0] == DETECTION_CLASSES.index("car")
    assert t["gt_instance"][0] >= 0 and (t["gt_labels"][1:] == -1).all()


def test_agent_future_in_current_frame_with_mask_at_scene_end(tables):
    t = scene_targets(tables, "scene-0001", 0)
    steps = np.arange(1, 13)
    valid = steps < 8  # the scene has 8 samples, so steps 1..7 exist
    np.testing.assert_array_equal(t["agent_fut_mask"][0], valid.astype(np.float32))
    expected_y = 20.0 + 2.0 * steps[valid] - LIDAR_AHEAD
    np.testing.assert_allclose(t["agent_fut_traj"][0, valid, 1], expected_y, atol=1e-5)
    np.testing.assert_allclose(t["agent_fut_traj"][0, valid, 0], 3.0, atol=1e-5)
    np.testing.assert_allclose(t["agent_fut_yaw"][0, valid], np.pi / 2, atol=1e-6)
    assert (t["agent_fut_traj"][0, ~valid] == 0).all()


def test_ego_future_and_mask(tables):
    t0 = scene_targets(tables, "scene-0001", 0)
    np.testing.assert_allclose(t0["ego_fut_traj"][:, 1], EGO_X[1:7], atol=1e-5)
    np.testing.assert_allclose(t0["ego_fut_traj"][:, 0], 0.0, atol=1e-5)
    assert t0["ego_fut_mask"].tolist() == [1] * 6
    t3 = scene_targets(tables, "scene-0001", 3)
    np.testing.assert_allclose(t3["ego_fut_traj"][:4, 1], np.array(EGO_X[4:]) - EGO_X[3], atol=1e-5)
    assert t3["ego_fut_mask"].tolist() == [1, 1, 1, 1, 0, 0]
    assert scene_targets(tables, "scene-0001", 7)["ego_fut_mask"].sum() == 0


@pytest.mark.parametrize(
    ("scene", "frame", "command"),
    [
        ("scene-0001", 0, COMMAND_FORWARD),
        ("scene-0002", 0, COMMAND_LEFT),  # 6 m to the left: lidar x = -6
        ("scene-0002", 5, COMMAND_LEFT),  # last valid point 2 m left: x = -2, on the threshold
        ("scene-0002", 6, COMMAND_FORWARD),  # only 1 m left
        ("scene-0003", 0, COMMAND_RIGHT),
        ("scene-0003", 7, COMMAND_FORWARD),  # no future: FORWARD
    ],
)
def test_planning_command(tables, scene, frame, command):
    assert scene_targets(tables, scene, frame)["command"] == command


def test_ego_status_from_backward_differences(tables):
    # x(t) = 5 t + t^2: velocities over the first two intervals 5.5 and 6.5 m/s, accel 2 m/s^2.
    np.testing.assert_allclose(scene_targets(tables, "scene-0001", 0)["ego_status"], [0, 0, 0, 0])
    np.testing.assert_allclose(
        scene_targets(tables, "scene-0001", 1)["ego_status"], [5.5, 0, 0, 0], atol=1e-5
    )
    np.testing.assert_allclose(
        scene_targets(tables, "scene-0001", 2)["ego_status"], [6.5, 2.0, 0, 0], atol=1e-4
    )


def test_occupancy_cells_of_the_car(tables):
    t = scene_targets(tables, "scene-0001", 0)
    # frame 0: x in [2, 4] -> columns 34, 35; y in [16.81, 21.31] -> rows 49..52.
    expected = np.zeros(GRID.shape, np.uint8)
    expected[49:53, 34:36] = 1
    np.testing.assert_array_equal(t["occ_future"][0], expected)
    # frame 1: the car is 2 m further, y in [18.81, 23.31] -> rows 51..54 (current frame kept).
    expected = np.zeros(GRID.shape, np.uint8)
    expected[51:55, 34:36] = 1
    np.testing.assert_array_equal(t["occ_future"][1], expected)
    late = scene_targets(tables, "scene-0001", 6)["occ_future"]
    assert late[1].sum() == 8 and late[2:].sum() == 0  # frames past the scene end stay empty


def test_map_masks_and_vectors(tables, dataroot):
    layers = map_raster.load_map_expansion(dataroot / "maps" / "expansion" / "loc-straight.json")
    m = map_raster.map_targets(layers, tables.scene_inputs(0).lidar2global[0], GRID)
    drivable = np.zeros(GRID.shape, np.uint8)
    drivable[:, 27:37] = 1  # |Y| <= 5 -> lidar x in [-5, 5]
    np.testing.assert_array_equal(m["map_masks"][MAP_CLASSES.index("drivable_area")], drivable)
    divider = np.zeros(GRID.shape, np.uint8)
    divider[:, 33] = 1  # Y = -1.5 -> x = 1.5, the centre of column 33
    np.testing.assert_array_equal(m["map_masks"][MAP_CLASSES.index("lane_divider")], divider)
    crossing = np.zeros(GRID.shape, np.uint8)
    crossing[61:64, 27:37] = 1  # X in [30, 34] -> y in [29.06, 33.06], clipped at 32
    np.testing.assert_array_equal(m["map_masks"][MAP_CLASSES.index("ped_crossing")], crossing)

    labels = m["map_vector_labels"]
    names = [MAP_VECTOR_CLASSES[k] for k in labels[labels >= 0]]
    assert names == ["divider", "boundary", "boundary", "ped_crossing"]  # nearest first
    expected = np.stack([np.full(20, 1.5), np.linspace(-32.0, 32.0, 20)], 1)
    np.testing.assert_allclose(m["map_vectors"][0], expected, atol=1e-4)
    crossing_vec = m["map_vectors"][3]
    np.testing.assert_allclose(crossing_vec[0], [-5.0, 32.0], atol=1e-4)  # seam joined
    np.testing.assert_allclose(crossing_vec[-1], [5.0, 32.0], atol=1e-4)


def test_polyline_marks_every_cell_it_crosses_and_nothing_for_a_single_point():
    # a diagonal from (0.2, 0.2) to (2.8, 0.7) and on up to (2.8, 2.6), in 1 m cells
    cells = map_raster.draw_polyline(np.array([[0.2, 0.2], [2.8, 0.7], [2.8, 2.6]]), GRID)
    rows, cols = np.nonzero(cells)
    marked = sorted(zip((rows - 32).tolist(), (cols - 32).tolist(), strict=True))
    assert marked == [(0, 0), (0, 1), (0, 2), (1, 2), (2, 2)]  # (y, x) cell corners
    assert not map_raster.draw_polyline(np.array([[0.5, 0.5]]), GRID).any()
    assert not map_raster.draw_polyline(np.array([[40.0, 0.0], [50.0, 0.0]]), GRID).any()


def test_clipping_keeps_the_pieces_inside_the_grid_and_joins_a_ring_across_its_seam():
    def clipped(points):
        return [p.tolist() for p in map_raster.clip_polyline(np.array(points, float), GRID)]

    # the grid is [-32, 32] m square: out, in, out again, back in
    line = [[-40.0, 0.0], [0.0, 0.0], [0.0, 40.0], [10.0, 40.0], [10.0, 0.0]]
    assert clipped(line) == [[[-32.0, 0.0], [0.0, 0.0], [0.0, 32.0]], [[10.0, 32.0], [10.0, 0.0]]]
    assert clipped([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]]) == [[[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]]]
    assert clipped([[40.0, -5.0], [40.0, 5.0]]) == []  # parallel to an edge, beyond it
    assert clipped([[32.0, -5.0], [32.0, 5.0]]) == [[[32.0, -5.0], [32.0, 5.0]]]  # on it
    # a ring starting inside that leaves through the top: one piece, joined at its first point
    ring = [[0.0, 20.0], [5.0, 40.0], [-5.0, 40.0], [0.0, 20.0]]
    (piece,) = map_raster.clip_polyline(np.array(ring), GRID)
    np.testing.assert_allclose(piece, [[-3.0, 32.0], [0.0, 20.0], [3.0, 32.0]])


def test_box_velocity_matches_devkit_rule():
    p = lambda x: np.array([x, 0.0, 0.0])  # noqa: E731
    np.testing.assert_allclose(
        targets.box_velocity((p(0), 0.0), (p(1), 0.5), (p(3), 1.0)), [3, 0, 0]
    )
    np.testing.assert_allclose(targets.box_velocity(None, (p(1), 0.5), (p(3), 1.0)), [4, 0, 0])
    assert np.isnan(targets.box_velocity(None, (p(1), 0.5), None)).all()
    assert np.isnan(targets.box_velocity((p(0), 0.0), (p(1), 2.0), None)).all()  # gap > 1.5 s


def test_occupancy_mask_marks_frames_past_the_scene_end(tables):
    # 8 frames: from frame 6 only frames 6 and 7 exist (current + 1 future), from 3 all five.
    np.testing.assert_array_equal(
        scene_targets(tables, "scene-0001", 6)["occ_mask"], [1, 1, 0, 0, 0]
    )
    np.testing.assert_array_equal(scene_targets(tables, "scene-0001", 3)["occ_mask"], [1] * 5)


def test_lidar2global_is_the_sample_pose(tables):
    t = scene_targets(tables, "scene-0001", 2)
    np.testing.assert_allclose(t["lidar2global"], tables.scene_inputs(0).lidar2global[2], atol=1e-4)
