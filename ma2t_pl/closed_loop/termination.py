"""The criteria that end a route early: its time limit, a blocked car, a car far off its route.

Bench2Drive ends a route when the route is completed or when one of these fires (leaderboard 2.0's
``RouteScenario._create_test_criteria`` and ``_create_timeout_behavior``):

* ``RouteTimeoutBehavior`` (``scenario_runner/srunner/scenariomanager/timer.py``): the time
  limit starts at ``MIN_TIMEOUT`` and grows, each time the car passes route points (the same
  passing test as route completion, 3 points ahead), by the distance passed over
  ``TIMEOUT_ROUTE_PERC`` % of the speed limit; past it the route ends with ``route_timeout``.
* ``ActorBlockedTest(min_speed=0.1, max_time=60)``: slower than 0.1 m/s for 60 s ends it with
  ``vehicle_blocked``.
* ``InRouteTest(offroad_max=30)``: more than 30 m from the route ends it with ``route_dev``.

None of the three has a penalty factor; each leaves the route incomplete, so it scores its
completion times its penalty and is no success.

Departs: Bench2Drive's limit starts at 300 s with 10 % of the speed limit, made for CARLA routes
of one to several minutes; the synthetic routes last 20-60 s, so the limit here starts at
``MIN_TIMEOUT_S`` = 30 s and grows by the distance passed at ``TIMEOUT_SPEED_SHARE`` = 50 % of the
road's speed limit (the scene's cruise speed), that is, twice the free-flow time: a car that
keeps moving always has time, one that stands still for long on a short route times out within
about half a minute instead of five.
"""

from __future__ import annotations

import numpy as np

MIN_TIMEOUT_S = 30.0  # Bench2Drive: 300
TIMEOUT_SPEED_SHARE = 0.5  # Bench2Drive: TIMEOUT_ROUTE_PERC = 10 %
TIMEOUT_WINDOW = 3  # RouteTimeoutBehavior._wsize
BLOCKED_SPEED = 0.1  # m/s, ActorBlockedTest min_speed
BLOCKED_TIME_S = 60.0  # s, ActorBlockedTest max_time
OFFROAD_MAX_M = 30.0  # m, InRouteTest offroad_max


class RouteTimeout:
    """Bench2Drive's ``RouteTimeoutBehavior`` with the limits above."""

    def __init__(
        self,
        route: np.ndarray,
        speed_limit: float,
        min_timeout: float = MIN_TIMEOUT_S,
        speed_share: float = TIMEOUT_SPEED_SHARE,
    ) -> None:
        if speed_limit <= 0 or speed_share <= 0:
            raise ValueError("speed_limit and speed_share must be positive")
        self.route = np.asarray(route, dtype=np.float64)
        seg = np.diff(self.route, axis=0)
        fwd = seg / np.linalg.norm(seg, axis=1, keepdims=True)
        self.forward = np.concatenate([fwd, fwd[-1:]], axis=0)
        self.accum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
        self.timeout_speed = speed_limit * speed_share
        self.limit = float(min_timeout)
        self._index = 0

    def update(self, elapsed: float, position: np.ndarray) -> bool:
        """Advance with the car's box centre; True once ``elapsed`` seconds exceed the limit."""
        position = np.asarray(position, dtype=np.float64)
        new = self._index
        for i in range(self._index, min(self._index + TIMEOUT_WINDOW + 1, len(self.route))):
            if float((position - self.route[i]) @ self.forward[i]) > 0.0:
                new = i
        if new > self._index:
            self.limit += (self.accum[new] - self.accum[self._index]) / self.timeout_speed
            self._index = new
        return elapsed > self.limit


class BlockedTest:
    """Bench2Drive's ``ActorBlockedTest``: True once the car was slow for ``max_time`` s."""

    def __init__(self, min_speed: float = BLOCKED_SPEED, max_time: float = BLOCKED_TIME_S):
        self.min_speed, self.max_time = min_speed, max_time
        self._since: float | None = None

    def update(self, time: float, speed: float) -> bool:
        if speed >= self.min_speed:
            self._since = None
            return False
        if self._since is None:
            self._since = time
        return time - self._since >= self.max_time
