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
    brake_lights: bool = False  # lit rear lamps (vehicles braking or holding at a standstill)


@dataclass
class Prop:
    """A piece of street furniture the cameras see but the annotations do not list: a traffic
    light's pole and head, a stop sign. Rendered as a box; ``state`` is what it shows now."""

    kind: str  # "pole", "signal_head" or "stop_sign"
    center: tuple[float, float, float]  # global frame
    size: tuple[float, float, float]  # width (across the face), depth, height
    yaw: float  # the direction the face looks towards, global frame
    state: str = ""  # signal heads: "green", "yellow" or "red"


@dataclass
class Frame:
    """One keyframe: ego pose, annotations and (optionally) the six rendered camera images."""

    timestamp_us: int
    ego_translation: tuple[float, float, float]
    ego_yaw: float
    agents: list[AgentState] = field(default_factory=list)
    images: dict[str, np.ndarray] | None = None  # camera name -> uint8 [H, W, 3]
    props: list[Prop] = field(default_factory=list)
    scenario: SampleScenario | None = None


@dataclass
class SampleScenario:
    """What decides one keyframe's next 3 s, and the traffic rules in force (the synthetic
    expansion file's per-sample record)."""

    ability: str = ""  # one of spec.ABILITIES, "" for free driving
    tags: list[str] = field(default_factory=list)  # the causes that bind the ego, e.g. "red_light"
    light_states: dict[str, str] = field(default_factory=dict)  # traffic light token -> colour
    stop_line: np.ndarray | None = None  # [2, 2] the next stop line on the ego's route, global
    stop_rule: str = "none"  # one of spec.STOP_RULE_NAMES: what that line demands now
    # the road user the ego's driver follows or brakes for now: (instance id, free gap in m
    # along the ego's path, its speed along that path in m/s); None on a free road
    lead: tuple[str, float, float] | None = None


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
    (:mod:`datamodules.synthetic.arclines`) and the lanes that continue it."""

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
    stop_lines: list[StopLineGeometry] = field(default_factory=list)


@dataclass
class StopLineGeometry:
    """A stop line across the lanes of one approach (the expansion's ``stop_line``, its polygon
    a thin ring around ``points``) and, for a signalised one, its traffic light."""

    token: str  # stable within the scene's map, e.g. "junction2-route"
    points: np.ndarray  # [2, 2] the line's ends, global frame
    kind: str  # "TRAFFIC_LIGHT" or "STOP_SIGN" (nuScenes stop_line_type)
    light_poses: list[tuple[float, float, float, float]] = field(default_factory=list)
    # ^ the signal heads of a signalised line: x, y, z, facing yaw (global)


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
    scenarios: list[str] = field(default_factory=list)  # the scenario catalogue's names in use
