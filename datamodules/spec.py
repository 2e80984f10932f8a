"""The one place for the data contract: camera rig, classes, horizons, BEV grid and batch layout.

Everything that reads or produces samples (generator, reader, models, metrics) imports these
names instead of repeating them.

Frames and conventions (the same as UniAD/VAD on nuScenes):

* **Ego frame**: x forward, y left, z up (nuScenes ``ego_pose``/``calibrated_sensor``).
* **Lidar frame** (``LIDAR_TOP``): x right, y forward, z up; the sensor sits 0.94 m ahead of the
  rear axle (``rig.LIDAR_TRANSLATION``) with a -90 degree yaw relative to the ego frame, as on the
  real nuScenes rig. All targets are in this frame, like UniAD's and VAD's.
* **Camera frame**: x right, y down, z forward (OpenCV pinhole).
* **Yaw** of a box in the lidar frame: angle of the box's length axis from +x, counter-clockwise.
* **Planning command** (UniAD's rule, ``trajectory_api.py``): on the last valid future ego point
  in the lidar frame, ``x >= 2 m`` -> RIGHT (0), ``x <= -2 m`` -> LEFT (1), else FORWARD (2).
* **BEV grid**: a raster over the lidar frame. Cell ``(row i, column j)`` has its centre at
  ``x = x_min + (j + 0.5) * res``, ``y = y_min + (i + 0.5) * res``: columns run to the right,
  rows run forward (row 0 is behind the ego). Flip rows to draw with forward at the top.

Batch layout (keys of a collated batch; ``B`` batch, ``N`` cameras, ``A`` max agents, ``V`` max
map vectors, ``Hb x Wb`` the BEV grid)::

    img               float32 [B, N, 3, H, W]   pixels in [0, 1], camera order = CAMERA_NAMES
    lidar2img         float32 [B, N, 4, 4]      lidar frame -> image pixels (homogeneous)
    cam_intrinsic     float32 [B, N, 3, 3]
    cam2lidar         float32 [B, N, 4, 4]
    ego_status        float32 [B, 4]            EGO_STATUS_FIELDS: CAN bus, else ego-pose history
    command           int64   [B]               RIGHT / LEFT / FORWARD
    ego_fut_traj      float32 [B, 6, 2]         future ego (x, y) in the current lidar frame
    ego_fut_mask      float32 [B, 6]            1 where the future sample exists
    gt_boxes          float32 [B, A, 9]         x, y, z, w, l, h, yaw, vx, vy (lidar frame)
    gt_labels         int64   [B, A]            index into DETECTION_CLASSES, -1 = padding
    gt_instance       int64   [B, A]            dataset-wide instance index, -1 = padding
    agent_mask        bool    [B, A]            True for real agents
    agent_fut_traj    float32 [B, A, 12, 2]     future centres (x, y), current lidar frame
    agent_fut_yaw     float32 [B, A, 12]        future yaw, current lidar frame
    agent_fut_mask    float32 [B, A, 12]        1 where the agent is annotated at that step
    map_masks         float32 [B, 3, Hb, Wb]    MAP_CLASSES rasters
    map_vectors       float32 [B, V, 20, 2]     polylines (x, y), MAP_VECTOR_CLASSES
    map_vector_labels int64   [B, V]            -1 = padding
    occ_future        float32 [B, 5, Hb, Wb]    OCC_CLASSES occupancy, current + 4 future frames
    occ_mask          float32 [B, 5]            1 where that frame exists (0 past the scene end)
    lidar2global      float32 [B, 4, 4]         the sample's lidar frame -> global frame
    prev_img          float32 [B, T, N, 3, H, W] with ``history=T``: the previous T keyframes'
                                                images, nearest first (before a scene's first
                                                frame: that frame's own)
    prev_lidar2img    float32 [B, T, N, 4, 4]   their lidar2img (previous lidar frame -> pixels)
    prev2lidar        float32 [B, T, 4, 4]      previous lidar frames -> this sample's lidar frame
    prev_valid        bool    [B, T]            False for frames before the scene's first
    ability           int64   [B]               the Bench2Drive ability whose scenario decides
                                                the sample's next 3 s (index into ABILITIES),
                                                ABILITY_NONE = -1 for free driving; for the
                                                metrics only, no model may read it
    stop_line         float32 [B, 2, 2]         the next stop line on the ego's route (its two
                                                ends, x, y, current lidar frame), zeros if none
    stop_rule         int64   [B]               what that line demands now: STOP_RULE_NONE,
                                                STOP_RULE_RED_LIGHT (red, or yellow the expert
                                                stops for), STOP_RULE_STOP_SIGN (a stop sign the
                                                ego has not yet come to a stop at)
    lead              float32 [B, 4]            the road user the expert follows or brakes for
                                                now: labelled (0 without the synthetic
                                                expansion), present, free gap along the ego's
                                                path (m), its speed along that path (m/s)
    scene_index       int64   [B]               index of the scene in the dataset
    frame_index       int64   [B]               index of the sample within its scene
    timestamp         int64   [B]               microseconds, as nuScenes
    sample_token      list[str]
    scene_token       list[str]
"""

from __future__ import annotations

from dataclasses import dataclass

CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_FRONT_LEFT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)
LIDAR_NAME = "LIDAR_TOP"

# nuScenes full-size images; the rig's intrinsics scale with the configured image width.
NUSCENES_IMAGE_SIZE = (1600, 900)  # (width, height)

DETECTION_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)

# nuScenes category name -> detection class (the devkit's category_to_detection_name).
CATEGORY_TO_DETECTION: dict[str, str] = {
    "vehicle.car": "car",
    "vehicle.truck": "truck",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.trailer": "trailer",
    "vehicle.construction": "construction_vehicle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "vehicle.motorcycle": "motorcycle",
    "vehicle.bicycle": "bicycle",
    "movable_object.trafficcone": "traffic_cone",
    "movable_object.barrier": "barrier",
}

# Classes whose boxes fill the occupancy targets (UniAD's occupancy covers vehicles).
OCC_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "motorcycle",
    "bicycle",
)

MAP_CLASSES: tuple[str, ...] = ("drivable_area", "lane_divider", "ped_crossing")
MAP_VECTOR_CLASSES: tuple[str, ...] = ("divider", "ped_crossing", "boundary")
MAP_VECTOR_POINTS = 20

EGO_STATUS_FIELDS: tuple[str, ...] = ("speed", "accel_long", "accel_lat", "yaw_rate")

COMMAND_RIGHT, COMMAND_LEFT, COMMAND_FORWARD = 0, 1, 2
COMMAND_NAMES: tuple[str, ...] = ("RIGHT", "LEFT", "FORWARD")
COMMAND_THRESHOLD_M = 2.0

# Bench2Drive's five abilities (tools/ability_benchmark.py), in its order.
ABILITIES: tuple[str, ...] = (
    "merging",
    "overtaking",
    "emergency_brake",
    "give_way",
    "traffic_signs",
)
ABILITY_NONE = -1  # free driving: no scenario decides the sample's future
STOP_RULE_NONE, STOP_RULE_RED_LIGHT, STOP_RULE_STOP_SIGN = 0, 1, 2
STOP_RULE_NAMES: tuple[str, ...] = ("none", "red_light", "stop_sign")

KEYFRAME_HZ = 2.0
SAMPLES_PER_SCENE = 20  # 10 s at 2 Hz: many short scenes, each around its scenarios
SYNTHETIC_SCENES = 280  # the default synthetic dataset: 240 training and 40 validation scenes
SYNTHETIC_VAL_SCENES = 40
AGENT_FUTURE_STEPS = 12  # 6 s
PLAN_STEPS = 6  # 3 s
PLAN_DT = 1.0 / KEYFRAME_HZ  # s between a plan's waypoints (the first one PLAN_DT ahead)
OCC_FRAMES = 5  # current + 4 future

# nuScenes ego vehicle (Renault Zoe) footprint used for collision checks, metres.
EGO_WIDTH, EGO_LENGTH = 1.85, 4.084


@dataclass(frozen=True)
class BEVGrid:
    """A raster over the lidar frame (see the module docstring for the indexing).

    The default reaches 48 m ahead (lidar +y) and 16 m behind: a planner must see a stop line
    before it brakes for it, and at 10 m/s that is 26 m ahead plus the 30 m of its horizon.
    """

    x_min: float = -32.0
    x_max: float = 32.0
    y_min: float = -16.0
    y_max: float = 48.0
    resolution: float = 1.0

    def __post_init__(self) -> None:
        if self.resolution <= 0:
            raise ValueError(f"BEVGrid.resolution must be positive, got {self.resolution}")
        if self.x_max <= self.x_min or self.y_max <= self.y_min:
            raise ValueError("BEVGrid needs x_min < x_max and y_min < y_max")

    @property
    def width(self) -> int:
        return round((self.x_max - self.x_min) / self.resolution)

    @property
    def height(self) -> int:
        return round((self.y_max - self.y_min) / self.resolution)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)


DEFAULT_BEV_GRID = BEVGrid()
DEFAULT_IMAGE_SIZE = (128, 72)  # (width, height): nuScenes 1600 x 900 scaled by 0.08
MAX_AGENTS = 64
MAX_HISTORY = 4  # previous keyframes a sample may carry (2 s at 2 Hz)
MAX_MAP_VECTORS = 32
