"""Bench2Drive's target point: the route node the controller may steer at instead of the plan.

Bench2Drive's agents do not see the dense route. The leaderboard hands them a sparse one
(``leaderboard/utils/route_manipulation.py``, ``downsample_route(route, 50)``: a node at least
every 50 m, and wherever the road option changes: lane changes, junction entries and exits), and
each step their ``RoutePlanner(4.0, 50.0)`` (``Bench2DriveZoo/team_code/planner.py``) drops the
nodes the car has reached and returns the next one. The agent turns it into the lidar frame and
passes it to the controller as ``target``, which steers at it when it is straighter ahead than the
plan's aim point (:mod:`~ma2t_pl.closed_loop.controller`). It also keeps a standing plan from
steering: all waypoints at the origin aim 90 degrees right, and a target ahead overrides that.

Positions are world x, y of the rear axle (Bench2Drive's GNSS sits 1.4 m behind the vehicle's
centre, near its rear axle).
"""

from __future__ import annotations

import numpy as np


def downsample_route(
    route: np.ndarray, max_gap: float = 50.0, keep: np.ndarray | None = None
) -> np.ndarray:
    """Indices of the dense ``route`` ``[N, 2]`` that Bench2Drive's agents get as nodes.

    The first and last points, every point in ``keep`` (a boolean ``[N]`` mask: where the road
    option changes, which only the simulator knows), and the next point once more than
    ``max_gap`` metres were travelled since the last node, as ``downsample_route``.
    """
    route = np.asarray(route, dtype=np.float64)
    keep = np.zeros(len(route), dtype=bool) if keep is None else np.asarray(keep, dtype=bool)
    ids, dist = [0], 0.0
    for i in range(1, len(route)):
        if keep[i] or dist > max_gap or i == len(route) - 1:
            ids.append(i)
            dist = 0.0
        else:
            dist += float(np.linalg.norm(route[i] - route[i - 1]))
    return np.asarray(ids, dtype=np.int64)


class TargetPointPlanner:
    """Bench2Drive's ``RoutePlanner``: pops reached nodes, returns the next one (world x, y)."""

    def __init__(self, nodes: np.ndarray, min_distance: float = 4.0, max_distance: float = 50.0):
        nodes = np.asarray(nodes, dtype=np.float64)
        if nodes.ndim != 2 or nodes.shape[1] != 2 or len(nodes) < 1:
            raise ValueError(f"route nodes are [N >= 1, 2] world points, got {nodes.shape}")
        self.nodes = nodes
        self.min_distance = min_distance
        self.max_distance = max_distance
        self.first = 0  # index of the route's current first node

    def step(self, position: np.ndarray) -> np.ndarray:
        """The target node for the car at ``position``, after dropping the nodes it has reached.

        As Bench2Drive's ``run_step``: among the next nodes up to ``max_distance`` along the
        route, the farthest one within ``min_distance`` of the car becomes the first node (the
        route keeps at least two), and the node after the first is the target.
        """
        route = self.nodes[self.first :]
        if len(route) == 1:
            return route[0].copy()
        position = np.asarray(position, dtype=np.float64)
        to_pop, farthest, cumulative = 0, -np.inf, 0.0
        for i in range(1, len(route)):
            if cumulative > self.max_distance:
                break
            cumulative += float(np.linalg.norm(route[i] - route[i - 1]))
            distance = float(np.linalg.norm(route[i] - position))
            if farthest < distance <= self.min_distance:
                farthest, to_pop = distance, i
        self.first += min(to_pop, max(len(route) - 2, 0))
        return self.nodes[self.first + 1].copy()
