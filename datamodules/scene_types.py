"""Plain records of a driving scene, between the world generator and the nuScenes writer.

The generator (``world``) produces :class:`SceneLog` s; the writer turns any list of them into a
nuScenes dataroot. Tests build small scenes by hand with the same records, so the target code is
checked on data whose answers are known. All positions are in the global frame, metres; yaws in
radians, counter-clockwise from global +x.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class AgentState:
    """One annotated object at one keyframe."""

    instance_id: str  # stable across the frames of a scene
    category: str  # nuScenes category name, e.g. "vehicle.car"
    size: tuple[float, float, float]  # width, length, height
    center: tuple[float, float, float]  # box centre, global frame
    yaw: float  # heading of the length axis, global frame
    velocity: tuple[float, float]  # global frame, m/s
    attribute: str = ""  # nuScenes attribute name, e.g. "vehicle.moving" ("" = none)
    visibility: str = "4"  # nuScenes visibility token: "1" (0-40 %) ... "4" (80-100 %)


@dataclass
class Frame:
    """One keyframe: ego pose, annotations and (optionally) the six rendered camera images."""

    timestamp_us: int
    ego_translation: tuple[float, float, float]
    ego_yaw: float
    agents: list[AgentState] = field(default_factory=list)
    images: dict[str, np.ndarray] | None = None  # camera name -> uint8 [H, W, 3]


@dataclass
class CanPose:
    """One message of the nuScenes CAN bus expansion's ``<scene>_pose.json``.

    The position and yaw are the ego pose (global frame); the rates are in the ego frame
    (x forward, y left), as the CAN bus and IMU measure them at that instant.
    """

    utime: int  # microseconds, the same clock as the keyframe timestamps
    translation: tuple[float, float, float]
    yaw: float
    velocity: tuple[float, float, float]  # m/s, ego frame
    acceleration: tuple[float, float, float]  # m/s^2, ego frame
    rotation_rate: tuple[float, float, float]  # rad/s, ego frame


@dataclass
class LaneGeometry:
    """One lane in its direction of travel: the expansion's ``lane`` (or, inside a junction,
    ``lane_connector``) with its centreline as ``arcline_path_3`` records
    (:mod:`datamodules.arclines`) and the lanes that continue it."""

    arclines: list[dict]
    polygon: np.ndarray  # [K, 2] exterior ring, the lane's width either side of the centreline
    connector: bool = False
    outgoing: list[int] = field(default_factory=list)  # indices into ``MapGeometry.lanes``


@dataclass
class MapGeometry:
    """Map elements in the global frame, as the nuScenes map expansion stores them."""

    drivable_polygons: list[np.ndarray] = field(default_factory=list)  # each [K, 2], exterior ring
    lane_dividers: list[np.ndarray] = field(default_factory=list)  # each [K, 2] polyline
    road_dividers: list[np.ndarray] = field(default_factory=list)  # each [K, 2] polyline
    ped_crossings: list[np.ndarray] = field(default_factory=list)  # each [K, 2], exterior ring
    lanes: list[LaneGeometry] = field(default_factory=list)


@dataclass
class SceneLog:
    """A whole scene: its keyframes at 2 Hz, the map of its location and (optionally) the ego's
    CAN bus pose messages, which carry its speed, acceleration and yaw rate at every instant."""

    name: str
    location: str
    description: str
    frames: list[Frame]
    map: MapGeometry
    can_bus: list[CanPose] = field(default_factory=list)
