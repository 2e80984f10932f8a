"""The sensor rig of the synthetic car: six pinhole cameras and the top lidar, nuScenes-like.

This is the one place for mounting positions and intrinsics. The renderer casts rays with these
calibrations and the nuScenes writer stores them in ``calibrated_sensor``, so images and the
written tables agree by construction. Frames: ego x forward / y left / z up; camera OpenCV
(x right, y down, z forward); quaternions are (w, x, y, z) and rotate sensor -> ego.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datamodules.rotations import (
    matrix_to_quaternion,
    quaternion_to_matrix,
    yaw_matrix,
    yaw_quaternion,
)
from datamodules.spec import CAMERA_NAMES, NUSCENES_IMAGE_SIZE

# name -> (translation in the ego frame [m], yaw about ego z [deg], focal length at 1600 x 900 [px])
_CAMERA_MOUNTS: dict[str, tuple[tuple[float, float, float], float, float]] = {
    "CAM_FRONT": ((1.70, 0.02, 1.51), 0.0, 1266.0),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.49), -55.0, 1266.0),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 1266.0),
    "CAM_BACK": ((0.03, 0.0, 1.57), 180.0, 809.0),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 1266.0),
    "CAM_BACK_RIGHT": ((1.03, -0.48, 1.59), -110.0, 1266.0),
}
LIDAR_TRANSLATION = (0.94, 0.0, 1.84)
LIDAR_YAW_DEG = -90.0

# Columns are the OpenCV camera axes (x right, y down, z forward) in the ego frame at yaw 0.
_CAM_AXES_IN_EGO = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class SensorCalibration:
    """One sensor's calibration as nuScenes stores it in ``calibrated_sensor``."""

    channel: str
    translation: tuple[float, float, float]  # sensor origin in the ego frame
    rotation: tuple[float, float, float, float]  # sensor -> ego, (w, x, y, z)
    intrinsic: np.ndarray | None  # 3 x 3 for cameras, None for the lidar
    width: int = 0
    height: int = 0

    @property
    def rotation_matrix(self) -> np.ndarray:
        return quaternion_to_matrix(self.rotation)


def camera_rig(image_size: tuple[int, int]) -> list[SensorCalibration]:
    """The six cameras in ``CAMERA_NAMES`` order, intrinsics scaled to ``(width, height)``."""
    width, height = image_size
    if width <= 0 or height <= 0:
        raise ValueError(f"image_size must be positive (width, height), got {image_size}")
    sx, sy = width / NUSCENES_IMAGE_SIZE[0], height / NUSCENES_IMAGE_SIZE[1]
    rig = []
    for name in CAMERA_NAMES:
        translation, yaw_deg, focal = _CAMERA_MOUNTS[name]
        rotation = yaw_matrix(np.deg2rad(yaw_deg)) @ _CAM_AXES_IN_EGO
        intrinsic = np.array(
            [
                [focal * sx, 0.0, NUSCENES_IMAGE_SIZE[0] / 2 * sx],
                [0.0, focal * sy, NUSCENES_IMAGE_SIZE[1] / 2 * sy],
                [0.0, 0.0, 1.0],
            ]
        )
        rig.append(
            SensorCalibration(
                name, translation, matrix_to_quaternion(rotation), intrinsic, width, height
            )
        )
    return rig


def lidar_calibration() -> SensorCalibration:
    """LIDAR_TOP: 0.94 m ahead of the rear axle, yawed -90 degrees (lidar x = ego right, y = ego
    forward)."""
    return SensorCalibration(
        "LIDAR_TOP", LIDAR_TRANSLATION, yaw_quaternion(np.deg2rad(LIDAR_YAW_DEG)), None
    )
