"""Per-sample training targets from one scene's poses and boxes: pure numpy, no tables, no files.

The reader turns the nuScenes tables of a scene into a :class:`SceneInputs` (global frame); the
functions here move everything into each sample's ``LIDAR_TOP`` frame and build the arrays of the
batch layout in :mod:`datamodules.spec` (agents, futures, ego plan, command, ego status,
occupancy). Map rasters and vectors live in :mod:`datamodules.map_raster`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from datamodules.spec import (
    ABILITY_NONE,
    AGENT_FUTURE_STEPS,
    COMMAND_FORWARD,
    COMMAND_LEFT,
    COMMAND_RIGHT,
    COMMAND_THRESHOLD_M,
    DETECTION_CLASSES,
    MAX_AGENTS,
    OCC_CLASSES,
    OCC_FRAMES,
    PLAN_STEPS,
    STOP_RULE_NONE,
    BEVGrid,
)

_OCC_LABELS = np.array([DETECTION_CLASSES.index(c) for c in OCC_CLASSES])


@dataclass
class FrameBoxes:
    """The detection-class boxes of one sample, global frame."""

    center: np.ndarray  # [n, 3]
    size: np.ndarray  # [n, 3] width, length, height
    yaw: np.ndarray  # [n] heading of the length axis, counter-clockwise from global +x
    velocity: np.ndarray  # [n, 2] global, m/s (0 where the devkit's estimate is undefined)
    label: np.ndarray  # [n] index into DETECTION_CLASSES
    instance: np.ndarray  # [n] dataset-wide instance index


@dataclass
class ScenarioLabels:
    """A synthetic scene's per-sample scenario labels (global frame), for the metrics only."""

    ability: np.ndarray  # [S] int64 index into ABILITIES, ABILITY_NONE for free driving
    stop_line: np.ndarray  # [S, 2, 2] the next stop line on the ego's route (global)
    has_line: np.ndarray  # [S] bool
    stop_rule: np.ndarray  # [S] int64 STOP_RULE_*
    # [S, 4] labelled, present, free gap (m), speed (m/s) of the ego's lead; all 0 unlabelled
    lead: np.ndarray | None = None


@dataclass
class SceneInputs:
    """One scene's samples in time order, everything in the global frame."""

    timestamps: np.ndarray  # [S] microseconds
    ego2global: np.ndarray  # [S, 4, 4] ego pose at each LIDAR_TOP key frame
    lidar2global: np.ndarray  # [S, 4, 4]
    boxes: list[FrameBoxes]  # S entries
    can_bus: np.ndarray | None = None  # [M, 5] utime, speed, accel_long, accel_lat, yaw_rate
    scenario: ScenarioLabels | None = None  # synthetic scenes only


_warned_agent_overflow = False


def box_velocity(
    prev: tuple[np.ndarray, float] | None,
    current: tuple[np.ndarray, float],
    nxt: tuple[np.ndarray, float] | None,
    max_time_diff: float = 1.5,
) -> np.ndarray:
    """The devkit's ``box_velocity`` on (position, time in s) pairs; NaN where undefined."""
    if prev is None and nxt is None:
        return np.full(3, np.nan)
    first = prev if prev is not None else current
    last = nxt if nxt is not None else current
    dt = last[1] - first[1]
    if prev is not None and nxt is not None:
        max_time_diff *= 2
    if dt > max_time_diff or dt <= 0:
        return np.full(3, np.nan)
    return (np.asarray(last[0], dtype=np.float64) - np.asarray(first[0], dtype=np.float64)) / dt


def yaw_of(rotation: np.ndarray) -> float:
    """Heading of a rotation's x axis in the xy plane."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def boxes_in_frame(boxes: FrameBoxes, global2frame: np.ndarray) -> np.ndarray:
    """[n, 9] (x, y, z, w, l, h, yaw, vx, vy) in the frame ``global2frame`` maps into."""
    rot = global2frame[:3, :3]
    center = boxes.center @ rot.T + global2frame[:3, 3]
    yaw = boxes.yaw + yaw_of(rot)
    yaw = np.arctan2(np.sin(yaw), np.cos(yaw))
    vel = boxes.velocity @ rot[:2, :2].T
    return np.concatenate([center, boxes.size, yaw[:, None], vel], axis=1)


def scenario_targets(scene: SceneInputs, frame: int) -> dict[str, np.ndarray]:
    """``ability``, ``stop_line`` (current lidar frame), ``stop_rule`` and ``lead`` of one
    sample; free driving with no line and an unlabelled lead where the scene has no scenario
    labels (real nuScenes)."""
    labels = scene.scenario
    if labels is None or not labels.has_line[frame]:
        line = np.zeros((2, 2), np.float32)
    else:
        global2lidar = np.linalg.inv(scene.lidar2global[frame])
        pts = np.concatenate([labels.stop_line[frame], np.zeros((2, 1)), np.ones((2, 1))], axis=1)
        line = (pts @ global2lidar.T)[:, :2].astype(np.float32)
    return {
        "ability": np.int64(ABILITY_NONE if labels is None else labels.ability[frame]),
        "stop_line": line,
        "stop_rule": np.int64(STOP_RULE_NONE if labels is None else labels.stop_rule[frame]),
        "lead": np.zeros(4, np.float32)
        if labels is None or labels.lead is None
        else labels.lead[frame].astype(np.float32),
    }


def in_grid(xy: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """True for points inside the grid's range (half-open, like its cells)."""
    x, y = xy[..., 0], xy[..., 1]
    return (x >= grid.x_min) & (x < grid.x_max) & (y >= grid.y_min) & (y < grid.y_max)


def planning_command(traj: np.ndarray, mask: np.ndarray) -> int:
    """UniAD's rule on the last valid future point: x >= 2 m RIGHT, x <= -2 m LEFT, else FORWARD."""
    valid = np.flatnonzero(mask > 0)
    if valid.size == 0:
        return COMMAND_FORWARD
    x = traj[valid[-1], 0]
    if x >= COMMAND_THRESHOLD_M:
        return COMMAND_RIGHT
    if x <= -COMMAND_THRESHOLD_M:
        return COMMAND_LEFT
    return COMMAND_FORWARD


def ego_status(ego2global: np.ndarray, timestamps: np.ndarray) -> np.ndarray:
    """(speed, accel_long, accel_lat, yaw_rate) at the last pose, from backward differences.

    ``ego2global`` holds the current pose last and up to two earlier ones. Velocity is
    (p_t - p_{t-1}) / dt, acceleration the difference of the last two velocities, projected on
    the current heading (long) and its left normal (lat); the yaw rate is the wrapped heading
    change over dt. Missing history gives 0: at a scene's first sample everything is 0, at the
    second the accelerations are 0. Future poses are never used. Only for scenes without the
    CAN bus expansion (:func:`can_ego_status`): a planner cannot know the speed at a first
    sample from the poses, and such samples dominated the planning error (one in forty samples,
    a seventh of the blind planner's mean L2 on the synthetic data).
    """
    out = np.zeros(4)
    if len(ego2global) < 2:
        return out
    t = timestamps * 1e-6
    pos = ego2global[:, :2, 3]
    yaw = np.array([yaw_of(m) for m in ego2global])
    vel = np.diff(pos, axis=0) / np.diff(t)[:, None]
    out[0] = np.linalg.norm(vel[-1])
    dyaw = np.arctan2(np.sin(yaw[-1] - yaw[-2]), np.cos(yaw[-1] - yaw[-2]))
    out[3] = dyaw / (t[-1] - t[-2])
    if len(vel) >= 2:
        acc = (vel[-1] - vel[-2]) / (t[-1] - t[-2])
        heading = np.array([np.cos(yaw[-1]), np.sin(yaw[-1])])
        out[1] = acc @ heading
        out[2] = acc @ np.array([-heading[1], heading[0]])
    return out


CAN_MAX_AGE_US = 250_000  # an older CAN message does not describe the keyframe


def can_ego_status(can_bus: np.ndarray, timestamp_us: int) -> np.ndarray | None:
    """(speed, accel_long, accel_lat, yaw_rate) of the latest CAN message at or before the
    keyframe, as UniAD's ``can_bus`` input reads them; None if there is none within
    ``CAN_MAX_AGE_US``. Unlike :func:`ego_status` it knows the speed at a scene's first sample."""
    before = np.flatnonzero(can_bus[:, 0] <= timestamp_us)
    if before.size == 0 or timestamp_us - can_bus[before[-1], 0] > CAN_MAX_AGE_US:
        return None
    return can_bus[before[-1], 1:5].copy()


def fill_boxes(boxes: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """uint8 [Hb, Wb]: 1 where a cell centre lies inside any rotated box footprint."""
    xs = grid.x_min + (np.arange(grid.width) + 0.5) * grid.resolution
    ys = grid.y_min + (np.arange(grid.height) + 0.5) * grid.resolution
    cx, cy = np.meshgrid(xs, ys)  # [Hb, Wb], rows = y
    out = np.zeros(grid.shape, dtype=bool)
    for x, y, _, w, length, _, yaw in boxes[:, :7]:
        dx, dy = cx - x, cy - y
        c, s = np.cos(yaw), np.sin(yaw)
        along = dx * c + dy * s
        across = -dx * s + dy * c
        out |= (np.abs(along) <= length / 2) & (np.abs(across) <= w / 2)
    return out.astype(np.uint8)


def sample_targets(scene: SceneInputs, frame: int, grid: BEVGrid) -> dict[str, np.ndarray]:
    """Agent, ego-plan, command, ego-status and occupancy targets of one sample (spec layout)."""
    global _warned_agent_overflow
    lidar2global = scene.lidar2global[frame]
    global2lidar = np.linalg.inv(lidar2global)
    n_frames = len(scene.timestamps)

    boxes = boxes_in_frame(scene.boxes[frame], global2lidar)
    keep = np.flatnonzero(in_grid(boxes[:, :2], grid))
    keep = keep[np.argsort(np.linalg.norm(boxes[keep, :2], axis=1), kind="stable")]
    if keep.size > MAX_AGENTS:
        if not _warned_agent_overflow:
            warnings.warn(
                f"a sample has {keep.size} agents inside the BEV grid; keeping the nearest "
                f"MAX_AGENTS={MAX_AGENTS} (warned once)",
                stacklevel=2,
            )
            _warned_agent_overflow = True
        keep = keep[:MAX_AGENTS]
    n = keep.size
    instances = scene.boxes[frame].instance[keep]

    gt_boxes = np.zeros((MAX_AGENTS, 9), np.float32)
    gt_boxes[:n] = boxes[keep]
    labels = np.full(MAX_AGENTS, -1, np.int64)
    labels[:n] = scene.boxes[frame].label[keep]
    instance = np.full(MAX_AGENTS, -1, np.int64)
    instance[:n] = instances

    fut_traj = np.zeros((MAX_AGENTS, AGENT_FUTURE_STEPS, 2), np.float32)
    fut_yaw = np.zeros((MAX_AGENTS, AGENT_FUTURE_STEPS), np.float32)
    fut_mask = np.zeros((MAX_AGENTS, AGENT_FUTURE_STEPS), np.float32)
    for step in range(AGENT_FUTURE_STEPS):
        later = frame + 1 + step
        if later >= n_frames:
            break
        future = scene.boxes[later]
        rows = {inst: k for k, inst in enumerate(future.instance)}
        found = [(a, rows[inst]) for a, inst in enumerate(instances) if inst in rows]
        if not found:
            continue
        agents, idx = (np.array(v) for v in zip(*found, strict=True))
        moved = boxes_in_frame(_take(future, idx), global2lidar)
        fut_traj[agents, step] = moved[:, :2]
        fut_yaw[agents, step] = moved[:, 6]
        fut_mask[agents, step] = 1.0

    ego_traj = np.zeros((PLAN_STEPS, 2), np.float32)
    ego_mask = np.zeros(PLAN_STEPS, np.float32)
    for step in range(PLAN_STEPS):
        later = frame + 1 + step
        if later >= n_frames:
            break
        ego_traj[step] = (global2lidar @ scene.lidar2global[later][:, 3])[:2]
        ego_mask[step] = 1.0

    status = None
    if scene.can_bus is not None:
        status = can_ego_status(scene.can_bus, int(scene.timestamps[frame]))
    if status is None:
        first = max(0, frame - 2)
        status = ego_status(
            scene.ego2global[first : frame + 1], scene.timestamps[first : frame + 1]
        )

    occ = np.zeros((OCC_FRAMES, *grid.shape), np.uint8)
    occ_mask = np.zeros(OCC_FRAMES, np.float32)
    for k in range(OCC_FRAMES):
        if frame + k >= n_frames:
            break
        occ_mask[k] = 1.0
        frame_boxes = scene.boxes[frame + k]
        vehicles = np.flatnonzero(np.isin(frame_boxes.label, _OCC_LABELS))
        occ[k] = fill_boxes(boxes_in_frame(_take(frame_boxes, vehicles), global2lidar), grid)

    return {
        "gt_boxes": gt_boxes,
        "gt_labels": labels,
        "gt_instance": instance,
        "agent_mask": labels >= 0,
        "agent_fut_traj": fut_traj,
        "agent_fut_yaw": fut_yaw,
        "agent_fut_mask": fut_mask,
        "ego_fut_traj": ego_traj,
        "ego_fut_mask": ego_mask,
        "command": np.int64(planning_command(ego_traj, ego_mask)),
        "ego_status": status.astype(np.float32),
        "occ_future": occ,
        "occ_mask": occ_mask,
        "lidar2global": lidar2global.astype(np.float32),
    }


def camera_targets(
    lidar2global: np.ndarray,
    cam2global: np.ndarray,
    intrinsic: np.ndarray,
    stored_size: np.ndarray,
    image_size: tuple[int, int],
) -> dict[str, np.ndarray]:
    """lidar2img, intrinsics scaled to ``image_size`` and cam2lidar for [N] cameras.

    ``cam2global`` uses each camera's own ego pose, so on real nuScenes (cameras and lidar fire at
    different times) cam2lidar carries the ego motion between them, as UniAD's sensor2lidar.
    """
    scale = np.stack([image_size[0] / stored_size[:, 0], image_size[1] / stored_size[:, 1]], 1)
    k = intrinsic.copy()
    k[:, 0, :] *= scale[:, :1]
    k[:, 1, :] *= scale[:, 1:]
    cam2lidar = np.linalg.inv(lidar2global)[None] @ cam2global
    k4 = np.tile(np.eye(4), (len(k), 1, 1))
    k4[:, :3, :3] = k
    lidar2img = k4 @ np.linalg.inv(cam2lidar)
    return {
        "lidar2img": lidar2img.astype(np.float32),
        "cam_intrinsic": k.astype(np.float32),
        "cam2lidar": cam2lidar.astype(np.float32),
    }


def _take(boxes: FrameBoxes, idx: np.ndarray) -> FrameBoxes:
    return FrameBoxes(
        boxes.center[idx],
        boxes.size[idx],
        boxes.yaw[idx],
        boxes.velocity[idx],
        boxes.label[idx],
        boxes.instance[idx],
    )
