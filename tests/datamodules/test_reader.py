"""The reader on the constructed dataroot: scene order, poses, cameras and projection."""

from __future__ import annotations

import numpy as np

from datamodules import targets
from datamodules.nuscenes_reader import NuScenesTables, load_image
from datamodules.spec import CAMERA_NAMES
from tests.datamodules.constructed import EGO_X, FRAMES, IMAGE_SIZE, LIDAR_AHEAD, LIDAR_UP


def test_scenes_in_name_order_with_their_samples(dataroot):
    tables = NuScenesTables(dataroot, "v1.0-mini")
    assert [s["name"] for s in tables.scenes] == ["scene-0001", "scene-0002", "scene-0003"]
    assert [len(s) for s in tables.scene_samples] == [FRAMES] * 3
    assert tables.location(0) == "loc-straight"
    times = [tables.index["sample"][t]["timestamp"] for t in tables.scene_samples[0]]
    assert times == sorted(times)


def test_lidar_pose_follows_the_ego(dataroot):
    tables = NuScenesTables(dataroot, "v1.0-mini")
    lidar2global = tables.scene_inputs(0).lidar2global
    np.testing.assert_allclose(lidar2global[3, :3, 3], [EGO_X[3] + LIDAR_AHEAD, 0.0, LIDAR_UP])
    # lidar x = ego right = global -y, lidar y = ego forward = global +x
    np.testing.assert_allclose(lidar2global[3, :3, 0], [0, -1, 0], atol=1e-9)
    np.testing.assert_allclose(lidar2global[3, :3, 1], [1, 0, 0], atol=1e-9)


def test_point_on_the_front_camera_axis_projects_to_the_resized_image_centre(dataroot):
    tables = NuScenesTables(dataroot, "v1.0-mini")
    token = tables.scene_samples[0][0]
    cams = tables.cameras(token)
    out_size = (2 * IMAGE_SIZE[0], 2 * IMAGE_SIZE[1])
    cam = targets.camera_targets(
        tables.lidar2global(token),
        np.stack([c.cam2global for c in cams]),
        np.stack([c.intrinsic for c in cams]),
        np.array([c.size for c in cams], np.float64),
        out_size,
    )
    front = CAMERA_NAMES.index("CAM_FRONT")
    cam_origin = cam["cam2lidar"][front][:3, 3]
    axis = cam["cam2lidar"][front][:3, 2]  # optical axis in the lidar frame
    np.testing.assert_allclose(axis, [0, 1, 0], atol=1e-6)  # looks forward
    point = np.append(cam_origin + 10.0 * axis, 1.0)
    uvw = cam["lidar2img"][front] @ point
    np.testing.assert_allclose(uvw[:2] / uvw[2], [out_size[0] / 2, out_size[1] / 2], atol=1e-3)
    np.testing.assert_allclose(cam["cam_intrinsic"][front][0, 2], out_size[0] / 2, atol=1e-4)


def test_images_load_resized_in_camera_order(dataroot):
    tables = NuScenesTables(dataroot, "v1.0-mini")
    cams = tables.cameras(tables.scene_samples[0][2])
    for c, cam in enumerate(cams):
        img = load_image(cam.image_path, cam.size, (16, 9))
        assert img.shape == (9, 16, 3) and img.dtype == np.uint8
        assert abs(int(img.mean()) - (30 * c + 2)) <= 2  # constant colour 30 c + frame
