"""Red lights run and stop signs not served, as Bench2Drive's criteria count them.

Two criteria of ``scenario_runner/srunner/scenariomanager/scenarioatomics/atomic_criteria.py``,
on the synthetic world's stop lines (:class:`datamodules.synthetic.traffic_control.StopControl`: one
line per junction approach, across its incoming lanes, with the direction ``inward`` of the traffic
it stops):

* ``RunningRedLightTest.update``: an infraction when the car's *tail* segment, from
  ``0.8 x`` its half length behind its centre to ``1 m`` behind its rear bumper, crosses the
  stop line of a light that is red, the car heading with the approach's traffic and its centre
  within ``DISTANCE_LIGHT`` (15 m) of the line; the same light is not counted twice in a row
  (``_last_red_light_id``). The tail, not the nose: a car that stops with its bumper over the line
  has not run the light, one that entered on yellow and whose tail crosses on red has.
* ``RunningStopTest.update``: a stop sign becomes the target once the car, heading with the
  approach, is within ``PROXIMITY`` (20 m, Bench2Drive's 20 waypoints of 1 m ahead of the car)
  of its trigger zone; from then a speed below ``SPEED_THRESHOLD`` (0.1 m/s) completes the stop;
  the car is affected once its centre is inside the zone; when it leaves the zone's reach (its
  centre past the line, or off to the side) an affected car that never stopped has run the sign.

Departs: CARLA's trigger volumes are boxes the map places; here a stop sign's zone is the
approach from its line back ``STOP_ZONE_M`` (4.5 m, the world's own stop zone,
``traffic_control.STOP_ZONE``) across the line's length, and a light's lane test is the line's own
extent instead of Bench2Drive's ``0.4 x`` lane width either side of the lane's centre.
"""

from __future__ import annotations

import numpy as np

from datamodules.synthetic.traffic_control import (
    RED,
    STOP_SIGN,
    STOP_ZONE,
    TRAFFIC_LIGHT,
    StopControl,
)
from ma2t_pl.closed_loop.scoring import Infraction, InfractionKind

DISTANCE_LIGHT = 15.0  # m, RunningRedLightTest.DISTANCE_LIGHT
STOP_ZONE_M = STOP_ZONE  # m of approach before a stop line: the sign's trigger zone
PROXIMITY = 20.0  # m before the zone at which a stop sign becomes the target
SPEED_THRESHOLD = 0.1  # m/s, RunningStopTest.SPEED_THRESHOLD
LATERAL_MARGIN = 0.5  # m beyond the line's ends that still count as its approach


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def segments_cross(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    """Whether segments ``p-q`` and ``a-b`` share a point (shapely's non-empty intersection)."""
    r, s = q - p, b - a
    denom = _cross(r, s)
    w = a - p
    if abs(denom) < 1e-12:  # parallel: they touch only if collinear and overlapping
        if abs(_cross(w, r)) > 1e-9:
            return False
        rr = float(r @ r)
        if rr < 1e-12:
            return bool(np.linalg.norm(w) < 1e-9)
        t0, t1 = sorted((float(w @ r) / rr, float((b - p) @ r) / rr))
        return t1 >= 0.0 and t0 <= 1.0
    t = _cross(w, s) / denom
    u = _cross(w, r) / denom
    return -1e-12 <= t <= 1 + 1e-12 and -1e-12 <= u <= 1 + 1e-12


def _heading(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw), np.sin(yaw)])


class RedLightTest:
    """Bench2Drive's ``RunningRedLightTest`` over the traffic-light lines of one scene."""

    def __init__(self, controls: list[StopControl]) -> None:
        self.lights = [c for c in controls if c.kind == TRAFFIC_LIGHT]
        self._last: str | None = None

    def step(
        self, time: float, centre: np.ndarray, yaw: float, half_length: float
    ) -> list[Infraction]:
        """The red lights run at ``time`` by the car with box ``centre``, heading ``yaw``."""
        centre = np.asarray(centre, dtype=np.float64)
        fwd = _heading(yaw)
        tail_close = centre - 0.8 * half_length * fwd
        tail_far = centre - (half_length + 1.0) * fwd
        events = []
        for light in self.lights:
            if light.token == self._last:
                continue
            a, b = light.points
            if np.linalg.norm((a + b) / 2 - centre) > DISTANCE_LIGHT:
                continue
            if light.state(time) != RED or float(fwd @ light.inward) <= 0.0:
                continue
            if segments_cross(tail_close, tail_far, a, b):
                self._last = light.token
                events.append(
                    Infraction(
                        InfractionKind.RED_LIGHT,
                        float(time),
                        (float(centre[0]), float(centre[1])),
                        light.token,
                    )
                )
        return events


class StopSignTest:
    """Bench2Drive's ``RunningStopTest`` over the stop-sign lines of one scene."""

    def __init__(self, controls: list[StopControl]) -> None:
        self.signs = [c for c in controls if c.kind == STOP_SIGN]
        self._target: StopControl | None = None
        self._stopped = False
        self._affected = False

    @staticmethod
    def _local(sign: StopControl, point: np.ndarray) -> tuple[float, float, float]:
        """``point`` along the approach (negative before the line), across it from the line's
        middle, and the line's half length."""
        a, b = sign.points
        mid = (a + b) / 2
        along = float((point - mid) @ sign.inward)
        across = float((point - mid) @ np.array([-sign.inward[1], sign.inward[0]]))
        return along, across, float(np.linalg.norm(b - a)) / 2

    def _reaches(self, sign: StopControl, centre: np.ndarray, before: float) -> bool:
        along, across, half = self._local(sign, centre)
        return -(STOP_ZONE_M + before) <= along <= 0.0 and abs(across) <= half + LATERAL_MARGIN

    def step(self, time: float, centre: np.ndarray, yaw: float, speed: float) -> list[Infraction]:
        """The stop signs run by the car with box ``centre``, heading ``yaw``, at ``speed``."""
        centre = np.asarray(centre, dtype=np.float64)
        if self._target is None:
            fwd = _heading(yaw)
            for sign in self.signs:
                if float(fwd @ sign.inward) > 0.0 and self._reaches(sign, centre, PROXIMITY):
                    self._target = sign
                    break
            return []
        sign = self._target
        if speed < SPEED_THRESHOLD:
            self._stopped = True
        if not self._affected and self._reaches(sign, centre, 0.0):
            self._affected = True
        events = []
        if not self._reaches(sign, centre, PROXIMITY):
            if self._affected and not self._stopped:
                events.append(
                    Infraction(
                        InfractionKind.STOP_SIGN,
                        float(time),
                        (float(centre[0]), float(centre[1])),
                        sign.token,
                    )
                )
            self._target, self._stopped, self._affected = None, False, False
        return events
