"""How far along its route the car is, and how much of it it drove outside the route's lanes.

Route completion is the larger factor of Bench2Drive's route score, and it is measured in a
particular way: not the nearest point of the route, but the last route point the car has passed,
searched in a small window ahead of the previous one, so a car that cuts across to a later part
of the route or drives back does not gain completion. This module follows the two criteria in
``scenario_runner/srunner/scenariomanager/scenarioatomics/atomic_criteria.py``:

* ``RouteCompletionTest.update``: route point ``i`` is passed when ``(car - p_i) . f_i > 0``
  (``f_i`` the route's direction there), for ``i`` up to 2 points past the last one passed;
  completion is the route length up to the last point passed, in percent, rounded to 2 digits,
  and becomes 100 for good once it is above 99 with the car within 10 m of the route's end.
* ``OutsideRouteLanesTest.update``: the same passing test, up to 3 points ahead; each newly
  passed stretch of route adds to the distance driven and, if the car is outside the route's
  lanes at that moment, to the distance driven outside; the share is their ratio in percent.
  Whether the car is outside its lanes (off the driving lanes, or in a lane of the wrong
  direction) is for the simulator to say: it knows the lanes.

The route is a dense polyline of world points (Bench2Drive's are 1 m apart, which the windows
assume: a car may pass at most 2 or 3 points per update); the car's position is its box centre,
as CARLA's actor location.
"""

from __future__ import annotations

import numpy as np

COMPLETION_WINDOW = 2  # RouteCompletionTest.WINDOWS_SIZE
OUTSIDE_WINDOW = 3  # OutsideRouteLanesTest.WINDOWS_SIZE
GOAL_PERCENT = 99.0  # RouteCompletionTest.PERCENTAGE_THRESHOLD
GOAL_DISTANCE_M = 10.0  # RouteCompletionTest.DISTANCE_THRESHOLD


class RouteProgress:
    """Route completion and the off-route share of one car on one route, updated every step."""

    def __init__(self, route: np.ndarray) -> None:
        route = np.asarray(route, dtype=np.float64)
        if route.ndim != 2 or route.shape[1] != 2 or len(route) < 2:
            raise ValueError(f"a route is [N >= 2, 2] world points, got {route.shape}")
        self.route = route
        seg = np.diff(route, axis=0)
        lengths = np.linalg.norm(seg, axis=1)
        if np.any(lengths <= 0):
            raise ValueError("a route may not repeat a point")
        fwd = seg / lengths[:, None]
        self.forward = np.concatenate([fwd, fwd[-1:]], axis=0)
        accum = np.concatenate([[0.0], np.cumsum(lengths)])
        self.length_m = float(accum[-1])
        self._percent = accum / self.length_m * 100.0
        self._index = 0  # last point passed, for completion
        self._outside_index = 0  # last point passed, for the off-route distance
        self.completion = 0.0
        self.reached_goal = False
        self.driven_m = 0.0
        self.outside_m = 0.0

    def _passed(self, position: np.ndarray, i: int) -> bool:
        return float(np.dot(position - self.route[i], self.forward[i])) > 0.0

    def update(self, position: np.ndarray, outside_lanes: bool = False) -> None:
        """One simulator step: the car's box centre (world x, y) and whether it is off its lanes."""
        position = np.asarray(position, dtype=np.float64)
        n = len(self.route)
        if not self.reached_goal:
            for i in range(self._index, min(self._index + COMPLETION_WINDOW + 1, n)):
                if self._passed(position, i):
                    self._index = i
                    self.completion = float(self._percent[i])
            self.completion = round(self.completion, 2)
            if (
                self.completion > GOAL_PERCENT
                and np.linalg.norm(position - self.route[-1]) < GOAL_DISTANCE_M
            ):
                self.reached_goal = True
                self.completion = 100.0
        for i in range(self._outside_index + 1, min(self._outside_index + OUTSIDE_WINDOW + 1, n)):
            if self._passed(position, i):
                step = float(np.linalg.norm(self.route[self._outside_index] - self.route[i]))
                self.driven_m += step
                if outside_lanes:
                    self.outside_m += step
                self._outside_index = i

    @property
    def outside_percent(self) -> float:
        """The share of the route distance driven that was driven outside the lanes, 0-100."""
        return self.outside_m / self.driven_m * 100.0 if self.driven_m > 0 else 0.0
