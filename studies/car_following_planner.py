"""A rule-based planner that drives this world's own rule behind what a perfect detector sees.

``ego_predictability.py`` shows that the IDM behind the one obstacle the ego's simulated driver
reacts to, along the ego's true route, beats the blind planner. A camera model
never gets that obstacle from the simulator: it gets boxes. This planner (PDM-style: Dauner et
al. 2023 drive the IDM along the route's centreline) takes the *true* boxes of the dataset
(``gt_boxes``: every annotated agent inside the BEV grid, with its velocity), finds the nearest
one in the ego's corridor by the simulator's own test (``agents.Simulation.obstacles``), reads
the ego's desired speed back from its CAN-bus acceleration (``ego_predictability.desired_speed``)
and rolls the IDM out for 3 s, the obstacle keeping its speed. Two paths for the corridor and
the waypoints:

* ``arc``: the arc of the ego's current yaw rate (what the ego status alone says);
* ``true_path``: the ego's true future path (privileged: it is the target's geometry), so that
  what is left is the speed profile alone;
* ``blind_path``: the path of the blind planner's own plan (fitted here by its protocol, mean
  of two seeds), re-timed by the rule: what the rule adds to a learned planner's geometry.

And the converse, ``blind_speed_true_path``: the distances the blind plan covers, placed along
the true path: the blind planner's error without its lateral part, i.e. what knowing the path
exactly (from the map, say) would be worth to it.

Besides them, ``kinematic``: the constant-acceleration, constant-yaw-rate rollout the models'
planners start from (``layers.kinematic_prior``), and ``blind`` itself. Planning L2 "at step"
(UniAD), val split::

    python studies/car_following_planner.py [--dataroot DIR --version v1.0-mini] [--val-scenes 40]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ego_predictability import LeadView, idm_distances  # noqa: E402
from planning_headroom import add_data_arguments, load_splits  # noqa: E402

from datamodules.spec import EGO_LENGTH, EGO_WIDTH, PLAN_STEPS  # noqa: E402
from datamodules.synthetic.agents import (  # noqa: E402
    CORRIDOR_BASE,
    CORRIDOR_MARGIN,
    CORRIDOR_OVERLAP,
    CORRIDOR_PER_SPEED,
)
from datamodules.synthetic.rig import LIDAR_TRANSLATION  # noqa: E402
from datamodules.synthetic.world import EGO_REAR_AXLE  # noqa: E402
from ma2t_pl.baselines import (  # noqa: E402
    PLAN_KEYS,
    fit_blind_planner,
    plan_l2_at_steps,
    select_blind_steps,
)
from ma2t_pl.models.layers import kinematic_prior  # noqa: E402

PATH_SPACING = 0.5  # m between resampled path points
PATH_EXTENSION = 100.0  # m a path is continued straight past its last point
EGO_CENTRE_AHEAD = EGO_REAR_AXLE - LIDAR_TRANSLATION[0]  # lidar origin -> box centre, along y
BOX_KEYS = ("gt_boxes", "agent_mask")


def resample(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A polyline ``[P, 2]`` (lidar frame, from the origin) continued straight by
    ``PATH_EXTENSION`` and resampled every ``PATH_SPACING``: arc length, points, headings."""
    moved = np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-6
    points = points[np.concatenate([[True], moved])]  # repeats (a standing ego) carry nothing
    if len(points) < 2:
        raise ValueError(f"a path needs two distinct points, got {points.tolist()}")
    step = points[-1] - points[-2]
    points = np.vstack([points, points[-1] + step / np.linalg.norm(step) * PATH_EXTENSION])
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, cum[-1], PATH_SPACING)
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    f = ((s - cum[i]) / seg[i])[:, None]
    xy = points[i] * (1 - f) + points[i + 1] * f
    d = points[i + 1] - points[i]
    return s, xy, np.arctan2(d[:, 1], d[:, 0])


def arc_path(speed: float, yaw_rate: float, length: float = PATH_EXTENSION) -> np.ndarray:
    """The arc the ego drives at its current yaw rate (``+y`` ahead, left toward ``-x``)."""
    curvature = yaw_rate / max(speed, 1.0)
    s = np.arange(0.0, length, PATH_SPACING)
    heading = np.pi / 2 + curvature * s
    steps = np.stack([np.cos(heading), np.sin(heading)], axis=1) * PATH_SPACING
    return np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)])


def waypoint_path(trajectory: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A plan's (or the target's) waypoints as a path from the origin; straight ahead when it
    goes nowhere (under 1 m)."""
    points = np.vstack([[0.0, 0.0], trajectory[mask > 0]])
    if np.linalg.norm(points[-1]) < 1.0:
        return np.array([[0.0, 0.0], [0.0, 1.0]])
    return points


def corridor_obstacle(
    path: tuple[np.ndarray, np.ndarray, np.ndarray], boxes: np.ndarray, speed: float
) -> tuple[float, float]:
    """Free gap to the nearest box ``[9]`` (lidar frame) reaching into the ego's corridor along
    ``path`` and that box's speed along the path; ``(inf, 0)`` when the corridor is clear. The
    test is ``agents.Simulation.obstacles``' (the ego yields to every road user)."""
    s, xy, heading = path
    front = EGO_LENGTH / 2
    reach = front + CORRIDOR_BASE + CORRIDOR_PER_SPEED * speed
    ahead = s - EGO_CENTRE_AHEAD  # arc length from the ego's centre
    on = (ahead >= 0) & (ahead <= reach)
    best, lead_speed = np.inf, 0.0
    for box in boxes:
        dist = np.where(on, np.linalg.norm(xy - box[:2], axis=1), np.inf)
        k = int(np.argmin(dist))
        dpsi = box[6] - heading[k]
        w, length = box[3], box[4]
        lat_ext = abs(length / 2 * np.sin(dpsi)) + abs(w / 2 * np.cos(dpsi))
        lon_ext = abs(length / 2 * np.cos(dpsi)) + abs(w / 2 * np.sin(dpsi))
        gap = ahead[k] - front - lon_ext
        if dist[k] < EGO_WIDTH / 2 + CORRIDOR_MARGIN + lat_ext and -CORRIDOR_OVERLAP < gap < best:
            best = float(gap)
            along = box[7] * np.cos(heading[k]) + box[8] * np.sin(heading[k])
            lead_speed = max(float(along), 0.0)
    return best, lead_speed


def follow(
    path: tuple[np.ndarray, np.ndarray, np.ndarray],
    speed: float,
    accel: float,
    gap: float,
    lead_speed: float,
) -> np.ndarray:
    """Waypoints ``[PLAN_STEPS, 2]``: the IDM's distances (``ego_predictability.idm_distances``,
    the obstacle keeping its speed) placed along ``path``."""
    s_path, xy, _ = path
    view = LeadView(0.0, speed, accel, gap, lead_speed, 0.0)
    covered = idm_distances(view, PLAN_STEPS, lead_accel=False)
    return np.stack([np.interp(covered, s_path, xy[:, 0]), np.interp(covered, s_path, xy[:, 1])], 1)


PATH_KINDS = ("arc", "true_path", "planned")


def car_following_plans(
    data: Mapping[str, Tensor], path_kind: str, planned: Tensor | None = None
) -> Tensor:
    """``[N, PLAN_STEPS, 2]``: the rule's plan for each sample, along the ``arc`` of its yaw
    rate, its ``true_path`` or the path of ``planned`` (``[N, PLAN_STEPS, 2]``, a planner's)."""
    if path_kind not in PATH_KINDS:
        raise ValueError(f"path_kind must be one of {PATH_KINDS}, got {path_kind!r}")
    if (path_kind == "planned") != (planned is not None):
        raise ValueError("planned waypoints go with path_kind='planned' and only with it")
    status = data["ego_status"].double().numpy()
    boxes = data["gt_boxes"].double().numpy()
    present = data["agent_mask"].bool().numpy()
    traj, mask = data["ego_fut_traj"].double().numpy(), data["ego_fut_mask"].numpy()
    if planned is not None:
        traj, mask = planned.detach().double().numpy(), np.ones(traj.shape[:2])
    plans = []
    for n in range(len(status)):
        speed, accel, _, yaw_rate = status[n]
        if path_kind == "arc":
            polyline = arc_path(speed, yaw_rate)
        else:
            polyline = waypoint_path(traj[n], mask[n])
        path = resample(polyline)
        gap, lead_speed = corridor_obstacle(path, boxes[n][present[n]], speed)
        plans.append(follow(path, speed, accel, gap, lead_speed))
    return torch.from_numpy(np.stack(plans)).to(data["ego_fut_traj"].dtype)


def along_true_path(plans: Tensor, data: Mapping[str, Tensor]) -> Tensor:
    """``plans`` ``[N, PLAN_STEPS, 2]`` moved onto each sample's true path: every waypoint at the
    arc length the plan has covered by then (its geometry dropped, its speed profile kept)."""
    traj, mask = data["ego_fut_traj"].double().numpy(), data["ego_fut_mask"].numpy()
    points = plans.detach().double().numpy()
    out = []
    for n in range(len(points)):
        s, xy, _ = resample(waypoint_path(traj[n], mask[n]))
        covered = np.cumsum(np.linalg.norm(np.diff(points[n], axis=0, prepend=0.0), axis=1))
        out.append(np.stack([np.interp(covered, s, xy[:, 0]), np.interp(covered, s, xy[:, 1])], 1))
    return torch.from_numpy(np.stack(out)).to(plans.dtype)


def report(
    train: Mapping[str, Tensor], val: Mapping[str, Tensor], seeds: tuple[int, ...] = (0, 1)
) -> dict[str, float]:
    """Planning L2 at 1 / 2 / 3 s and their mean of each planner; the three built on the blind
    planner are the mean over ``seeds`` of its protocol."""
    target, mask = val["ego_fut_traj"], val["ego_fut_mask"]
    plans = {
        "kinematic": [kinematic_prior(val["ego_status"], PLAN_STEPS)],
        "car_following_arc": [car_following_plans(val, "arc")],
        "car_following_true_path": [car_following_plans(val, "true_path")],
        "blind": [],
        "car_following_blind_path": [],
        "blind_speed_true_path": [],
    }
    for seed in seeds:
        model, _ = fit_blind_planner(train, select_blind_steps(train, seed), seed)
        blind = model.plan(val).detach()
        plans["blind"].append(blind)
        plans["car_following_blind_path"].append(car_following_plans(val, "planned", blind))
        plans["blind_speed_true_path"].append(along_true_path(blind, val))
    out: dict[str, float] = {}
    for name, runs in plans.items():
        scores = [plan_l2_at_steps(plan, target, mask) for plan in runs]
        out.update({f"{name}_{k}": float(np.mean([r[k] for r in scores])) for k in scores[0]})
    return out


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_data_arguments(parser)
    train, val = load_splits(parser.parse_args(argv), PLAN_KEYS, PLAN_KEYS + BOX_KEYS)
    result = report(train, val)
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
