"""Lane centrelines as the nuScenes map expansion stores them: ``arcline_path_3`` records.

An arcline path is a start pose ``(x, y, yaw)`` and three segments, each a left arc, a straight
or a right arc (``shape``, e.g. ``"LSL"``), with one ``radius`` for the arcs and a length per
segment (``segment_length``); a lane is a list of them. The devkit's ``discretize_lane`` walks
them with SE(2) exponentials (``nuscenes/map_expansion/arcline_path_utils.py``); this module
builds them from the road layout's lines and arcs and walks them the same way, so a lane written
by the generator and one read from a real nuScenes map expansion come out alike.

Only the shapes the layouts need are built: ``"LSL"`` / ``"RSR"`` (arcs at both ends, a
straight between; a zero length drops a segment), which the devkit reads like any other.
"""

from __future__ import annotations

import math

import numpy as np

Arcline = dict  # {"start_pose", "end_pose", "shape", "radius", "segment_length"}
Pose = tuple[float, float, float]  # x, y, yaw (rad, counter-clockwise from global +x)
STRAIGHT_RADIUS = 999.0  # any positive radius: a straight-only path has zero-length arcs
_SIGNS = {"L": 1.0, "S": 0.0, "R": -1.0}


def _advance(pose: Pose, curvature: float, length: float) -> Pose:
    """The pose ``length`` metres on from ``pose`` along constant ``curvature`` (1/m)."""
    x, y, yaw = pose
    turn = curvature * length
    if abs(curvature) < 1e-12:
        dx, dy = length, 0.0
    else:
        dx, dy = math.sin(turn) / curvature, (1.0 - math.cos(turn)) / curvature
    c, s = math.cos(yaw), math.sin(yaw)
    return (x + c * dx - s * dy, y + s * dx + c * dy, _wrap(yaw + turn))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _curvatures(arcline: Arcline) -> list[float]:
    return [_SIGNS[c] / arcline["radius"] for c in arcline["shape"]]


def make_arcline(start: Pose, shape: str, radius: float, lengths: list[float]) -> Arcline:
    """One ``arcline_path_3`` record, its ``end_pose`` computed."""
    if len(shape) != 3 or any(c not in _SIGNS for c in shape) or shape[0] == "S" or shape[2] == "S":
        raise ValueError(
            f"arcline shape must be arc, arc-or-straight, arc (e.g. 'LSL'), got {shape!r}"
        )
    if not radius > 0 or len(lengths) != 3 or min(lengths) < 0:
        raise ValueError(
            f"arcline needs a radius > 0 and three lengths >= 0, got {radius}, {lengths}"
        )
    record: Arcline = {
        "start_pose": [float(v) for v in start],
        "shape": shape,
        "radius": float(radius),
        "segment_length": [float(v) for v in lengths],
    }
    record["end_pose"] = list(pose_at(record, sum(lengths)))
    return record


def straight(start: Pose, length: float) -> Arcline:
    return make_arcline(start, "LSL", STRAIGHT_RADIUS, [0.0, length, 0.0])


def pose_at(arcline: Arcline, distance: float) -> Pose:
    """The pose ``distance`` metres along one arcline (clamped to its length)."""
    x, y, yaw = (float(v) for v in arcline["start_pose"])
    pose: Pose = (x, y, yaw)
    left = min(max(distance, 0.0), sum(arcline["segment_length"]))
    for curvature, length in zip(_curvatures(arcline), arcline["segment_length"], strict=True):
        step = min(left, length)
        pose = _advance(pose, curvature, step)
        left -= step
    return pose


def reverse(lane: list[Arcline]) -> list[Arcline]:
    """The same lane driven the other way: last arcline first, each from its end, turns mirrored
    (a left arc driven backwards is a right arc)."""
    mirror = {"L": "R", "S": "S", "R": "L"}
    out = []
    for a in reversed(lane):
        x, y, yaw = a["end_pose"]
        shape = "".join(mirror[c] for c in reversed(a["shape"]))
        out.append(
            make_arcline(
                (x, y, _wrap(yaw + math.pi)), shape, a["radius"], a["segment_length"][::-1]
            )
        )
    return out


def discretize_lane(lane: list[Arcline], resolution: float) -> np.ndarray:
    """Poses ``[K, 3]`` along a lane, every arcline from its start to its end at most
    ``resolution`` metres apart (each arcline's end repeated as the next one's start, as the
    devkit does)."""
    if not resolution > 0:
        raise ValueError(f"resolution must be > 0 metres, got {resolution}")
    poses = []
    for a in lane:
        length = sum(a["segment_length"])
        n = max(int(math.ceil(length / resolution)) + 1, 2)
        poses.extend(pose_at(a, d) for d in np.linspace(0.0, length, n))
    return np.array(poses, dtype=np.float64).reshape(-1, 3)
