"""Small hand-built scenes, written as nuScenes dataroots, whose targets are known by hand.

Scene ``scene-0001`` (location ``loc-straight``): the ego drives along global +x with
x(t) = 5 t + t^2 (t = 0.5 s per sample, 8 samples), yaw 0. The lidar sits 0.94 m ahead of the
ego origin, 1.84 m up, yawed -90 degrees, so a global point (X, Y, Z) seen from sample k is at
lidar (x, y, z) = (-Y, X - x_k - 0.94, Z - 1.84). One car drives ahead at 4 m/s (centre
(20 + 2 k, -3, 0.8), yaw 0, w/l/h 2 / 4.5 / 1.6); a pedestrian is 50 m to the left (outside the
grid) and an animal (not a detection class) sits in range. The map: drivable strip |Y| <= 5,
lane divider at Y = -1.5, ped crossing 30 <= X <= 34.

``scene-0002`` / ``scene-0003``: the same ego speed profile drifting 1 m per sample to the left
(global +y) / right, for the planning command.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datamodules.spec import CAMERA_NAMES
from datamodules.synthetic.scene_types import AgentState, Frame, MapGeometry, SceneLog

FRAMES = 8
IMAGE_SIZE = (32, 18)
EGO_X = [5 * (0.5 * k) + (0.5 * k) ** 2 for k in range(FRAMES)]  # 0, 2.75, 6, 9.75, ...
LIDAR_AHEAD, LIDAR_UP = 0.94, 1.84


def _map() -> MapGeometry:
    return MapGeometry(
        drivable_polygons=[np.array([[-50.0, -5.0], [150.0, -5.0], [150.0, 5.0], [-50.0, 5.0]])],
        lane_dividers=[np.array([[-50.0, -1.5], [150.0, -1.5]])],
        ped_crossings=[np.array([[30.0, -5.0], [34.0, -5.0], [34.0, 5.0], [30.0, 5.0]])],
    )


def _images(k: int) -> dict[str, np.ndarray]:
    return {
        name: np.full((IMAGE_SIZE[1], IMAGE_SIZE[0], 3), 30 * c + k, np.uint8)
        for c, name in enumerate(CAMERA_NAMES)
    }


def make_scene(name: str, location: str, drift: float) -> SceneLog:
    frames = []
    for k in range(FRAMES):
        agents = [
            AgentState("car-1", "vehicle.car", (2.0, 4.5, 1.6), (20.0 + 2 * k, -3.0, 0.8), 0.0,
                       (4.0, 0.0)),
            AgentState("ped-1", "human.pedestrian.adult", (0.6, 0.6, 1.8), (100.0 + k, 50.0, 0.9),
                       0.0, (2.0, 0.0)),
            AgentState("dog-1", "animal", (0.4, 0.8, 0.5), (EGO_X[k] + 8.0, 2.0, 0.3), 0.0,
                       (0.0, 0.0)),
        ]  # fmt: skip
        frames.append(
            Frame(
                timestamp_us=1_000_000 + 500_000 * k,
                ego_translation=(EGO_X[k], drift * k, 0.0),
                ego_yaw=0.0,
                agents=agents,
                images=_images(k),
            )
        )
    return SceneLog(name=name, location=location, description="hand-built", frames=frames,
                    map=_map())  # fmt: skip


def write_scenes(root: Path) -> Path:
    from datamodules.synthetic.nuscenes_writer import write_dataroot

    write_dataroot(
        root,
        "v1.0-mini",
        [
            make_scene("scene-0001", "loc-straight", 0.0),
            make_scene("scene-0002", "loc-left", 1.0),
            make_scene("scene-0003", "loc-right", -1.0),
        ],
    )
    return root
