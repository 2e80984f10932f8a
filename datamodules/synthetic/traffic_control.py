"""Traffic control at junctions: stop lines, traffic lights that cycle, stop signs, and the rule
every simulated vehicle (the ego included) drives by.

A controlled junction has one stop line per approach arm, across the arm's incoming lanes. A
signalised junction's arms are in two phase groups (the route's axis and the crossroad's); its
:class:`SignalPlan` cycles green -> yellow -> red for each group with an all-red interval
between them. Its signal heads hang over the far side of the junction square, facing the arm
they control, high enough that the front camera still sees them from the stop line. A stop-sign
junction puts stop signs on the route's axis only: the crossroad has priority.

The rule (:class:`StopRules`) says which lines demand a stop now; a driver stops at such a line
late, at a constant deceleration (``driver_model.stop_line_limits``). Drivers react to a light
``REACTION_TIME`` after it changes: they stop on red; on yellow unless they cannot stop
comfortably when they see it turn (a decision kept until the line is passed); and stand for
that long after it turns green. At a stop sign
the line holds until the vehicle has stood at it for ``STOP_SIGN_WAIT`` seconds and no
priority traffic could reach the junction within ``GAP_ACCEPTANCE`` seconds, even speeding up
at full acceleration to its desired speed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datamodules.synthetic.maneuvers import time_to_cover
from datamodules.synthetic.roads import APPROACH, LANE_WIDTH, PATH_STEP, Layout, Path
from datamodules.synthetic.scene_types import Prop, StopLineGeometry

GREEN, YELLOW, RED = "green", "yellow", "red"
TRAFFIC_LIGHT, STOP_SIGN = "TRAFFIC_LIGHT", "STOP_SIGN"
YELLOW_TIME = 3.0  # s
ALL_RED_TIME = 1.0  # s
YELLOW_STOP_DECEL = 3.5  # m/s^2: at the yellow onset, stop if this deceleration suffices
# s between a light's change and the drivers' reaction to it (a human's, about 1 s): for that
# long the camera shows the new colour while the ego still drives by the old one
REACTION_TIME = 1.0
STOP_SIGN_WAIT = 1.0  # s standing at the line before a stop sign is served
STOP_LINE_SETBACK = 3.0  # m from the square: room for a long vehicle turning out of it
STOPPED_SPEED = 0.2  # m/s
STOP_ZONE = 4.5  # m: a vehicle whose front is this close to the line stands "at the line"
GAP_ACCEPTANCE = 8.0  # s: priority traffic this close in time keeps a stop sign unserved (a
# standing start needs about 6 s to clear a junction square)
# signal heads, oversized so a 128 px camera reads them: one over the far side of the square
# above the lanes it faces (seen from the stop line), one on a post at the line's right end
HEAD_SIZE = (1.3, 0.5, 2.2)  # width across the face, depth, height (m)
HEAD_CENTRE_HEIGHT = 4.9  # m: its bottom clears a bus, the top BEV pillar samples it
NEAR_HEAD_SIZE = (0.9, 0.4, 1.6)
NEAR_HEAD_CENTRE_HEIGHT = 3.0
SIGN_SIZE = (1.2, 0.1, 1.2)
SIGN_CENTRE_HEIGHT = 2.2


@dataclass(frozen=True)
class SignalPlan:
    """A two-group fixed-time cycle: group 0 green, yellow, all red; group 1 the same."""

    green: tuple[float, float]  # green time of group 0 and 1, s
    offset: float  # where in its cycle the junction is at t = 0, s

    @property
    def cycle(self) -> float:
        return sum(self.green) + 2 * (YELLOW_TIME + ALL_RED_TIME)

    def state(self, group: int, t: float) -> str:
        u = (t + self.offset) % self.cycle
        start = 0.0 if group == 0 else self.green[0] + YELLOW_TIME + ALL_RED_TIME
        u = (u - start) % self.cycle
        if u < self.green[group]:
            return GREEN
        return YELLOW if u < self.green[group] + YELLOW_TIME else RED

    def next_change(self, group: int, t: float, to: str) -> float:
        """The first time >= ``t`` at which ``group`` turns ``to`` (to within 0.05 s)."""
        step = 0.05
        for k in range(int(2 * self.cycle / step) + 2):
            u = t + k * step
            if self.state(group, u) == to and self.state(group, u - step) != to:
                return u
        return t


@dataclass
class StopControl:
    """One approach's stop line and what controls it."""

    token: str
    kind: str  # TRAFFIC_LIGHT or STOP_SIGN
    points: np.ndarray  # [2, 2] line ends, global
    inward: np.ndarray  # [2] heading of the traffic it stops (unit)
    junction: int  # piece index
    group: int  # phase group (traffic lights)
    centre: np.ndarray  # [2] the junction square's centre
    plan: SignalPlan | None
    head: tuple[float, float, float, float]  # signal head or sign panel: x, y, z, facing yaw
    pole: tuple[float, float]  # x, y of its pole
    near: tuple[float, float] = (0.0, 0.0)  # x, y of the post at the line (traffic lights)
    square_radius: float = 12.0  # m from the centre within which a vehicle is in the junction

    def state(self, t: float) -> str:
        return self.plan.state(self.group, t) if self.plan is not None else RED

    def geometry(self) -> StopLineGeometry:
        heads = []
        if self.kind == TRAFFIC_LIGHT:
            heads = [self.head, (*self.near, NEAR_HEAD_CENTRE_HEIGHT, self.head[3])]
        return StopLineGeometry(self.token, self.points.copy(), self.kind, heads)


def _arm_frame(pose: np.ndarray, hw: float, angle: float) -> tuple[np.ndarray, float]:
    """Origin (the square's centre) and yaw of the arm at ``angle`` from the route's direction
    (0 straight on, +pi/2 left, -pi/2 right, pi the route's entry)."""
    yaw = float(pose[2])
    centre = pose[:2] + (APPROACH + hw) * np.array([np.cos(yaw), np.sin(yaw)])
    return centre, yaw + angle


def _at(origin: np.ndarray, yaw: float, x: float, y: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return origin + np.array([c * x - s * y, s * x + c * y])


def junction_controls(layout: Layout, rng: np.random.Generator) -> list[StopControl]:
    """The stop lines, signal plans and heads of every controlled junction of ``layout``."""
    controls: list[StopControl] = []
    hw, lanes = layout.half_width, layout.lanes
    road = lanes * LANE_WIDTH
    for k, (piece, pose) in enumerate(zip(layout.pieces, layout.poses, strict=False)):
        if piece.kind != "junction" or not piece.control:
            continue
        plan = None
        if piece.control == "light":
            green = (float(rng.uniform(6.0, 10.0)), float(rng.uniform(4.0, 7.0)))
            plan = SignalPlan(green, 0.0)
            plan = SignalPlan(green, float(rng.uniform(0.0, plan.cycle)))
        arms = [(np.pi, "entry", piece.crossing_before)]
        arms.append((piece.turn * np.pi / 2, "exit", piece.crossing_after))
        if piece.control == "light":
            for angle in (0.0, np.pi / 2, -np.pi / 2):
                if angle != piece.turn * np.pi / 2:
                    arms.append((angle, f"arm{round(np.degrees(angle))}", False))
        elif piece.turn != 0:
            arms[1] = (0.0, "ahead", False)  # stop signs on the route's axis only
        for angle, name, crossing in arms:
            centre, yaw = _arm_frame(pose, hw, angle)
            x = hw + (4.5 if crossing else STOP_LINE_SETBACK)
            # incoming traffic drives towards the centre (-x of the arm frame) on its +y half
            points = np.stack([_at(centre, yaw, x, 0.0), _at(centre, yaw, x, road)])
            inward = -np.array([np.cos(yaw), np.sin(yaw)])
            group = 0 if abs(np.sin(angle)) < 0.5 else 1
            if plan is not None:
                head_xy = _at(centre, yaw, -(hw + 1.0), road / 2)
                pole = _at(centre, yaw, -(hw + 1.0), hw + 0.6)
                head = (float(head_xy[0]), float(head_xy[1]), HEAD_CENTRE_HEIGHT, float(yaw))
                kind = TRAFFIC_LIGHT
            else:
                sign_xy = _at(centre, yaw, x + 0.5, hw + 0.9)
                pole = (float(sign_xy[0]), float(sign_xy[1]))
                head = (pole[0], pole[1], SIGN_CENTRE_HEIGHT, float(yaw))
                kind = STOP_SIGN
            controls.append(
                StopControl(
                    f"junction{k}-{name}",
                    kind,
                    points,
                    inward,
                    k,
                    group,
                    centre,
                    plan,
                    head,
                    (float(pole[0]), float(pole[1])),
                    tuple(float(v) for v in _at(centre, yaw, x + 0.3, hw + 0.9)),
                    hw + 3.0,
                )
            )
    return controls


def line_crossing(path: Path, control: StopControl) -> float | None:
    """Arc length at which ``path`` crosses ``control``'s line driving inward, or None."""
    a, b = control.points
    p, q = path.points[:-1], path.points[1:]
    d, e = q - p, b - a
    denom = d[:, 0] * e[1] - d[:, 1] * e[0]
    ok = np.abs(denom) > 1e-9
    safe = np.where(ok, denom, 1.0)
    w = a - p
    t = (w[:, 0] * e[1] - w[:, 1] * e[0]) / safe
    u = (w[:, 0] * d[:, 1] - w[:, 1] * d[:, 0]) / safe
    hit = ok & (t >= 0) & (t < 1) & (u >= -0.05) & (u <= 1.05)
    heading = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    hit &= heading @ control.inward > 0.5
    idx = np.flatnonzero(hit)
    if len(idx) == 0:
        return None
    return float((idx[0] + t[idx[0]]) * PATH_STEP)


def props_at(controls: list[StopControl], t: float) -> list[Prop]:
    """The poles, signal heads and signs of ``controls`` as the cameras see them at ``t``."""
    props: list[Prop] = []
    for c in controls:
        x, y, z, yaw = c.head
        if c.kind == TRAFFIC_LIGHT:
            props.append(Prop("signal_head", (x, y, z), HEAD_SIZE, yaw, c.state(t)))
            top = z + HEAD_SIZE[2] / 2
            props.append(Prop("pole", (c.pole[0], c.pole[1], top / 2), (0.25, 0.25, top), yaw))
            span = np.hypot(x - c.pole[0], y - c.pole[1])
            mid = ((x + c.pole[0]) / 2, (y + c.pole[1]) / 2, top - 0.1)
            arm_yaw = float(np.arctan2(y - c.pole[1], x - c.pole[0]))
            props.append(Prop("pole", mid, (0.15, span, 0.15), arm_yaw + np.pi / 2))
            nx, ny = c.near
            props.append(
                Prop(
                    "signal_head",
                    (nx, ny, NEAR_HEAD_CENTRE_HEIGHT),
                    NEAR_HEAD_SIZE,
                    yaw,
                    c.state(t),
                )
            )
            low = NEAR_HEAD_CENTRE_HEIGHT - NEAR_HEAD_SIZE[2] / 2
            props.append(Prop("pole", (nx, ny, low / 2), (0.15, 0.15, low), yaw))
        else:
            props.append(Prop("stop_sign", (x, y, z), SIGN_SIZE, yaw))
            low = z - SIGN_SIZE[2] / 2
            props.append(Prop("pole", (x, y, low / 2), (0.1, 0.1, low), yaw))
    return props


class StopRules:
    """The stop lines each vehicle meets on its path, and which of them demand a stop now."""

    def __init__(
        self,
        controls: list[StopControl],
        paths: list[Path | None],
        ignores: np.ndarray,
        priority: dict[int, list[int]],
    ) -> None:
        """``paths[i]`` is vehicle slot ``i``'s path (None: not a vehicle); ``ignores[i]``
        marks a vehicle that runs every light and sign; ``priority[junction]`` are the
        actor indices of the crossroad traffic a stop sign there yields to."""
        self.controls = controls
        rows, cols, s_line = [], [], []
        for i, path in enumerate(paths):
            if path is None or ignores[i]:
                continue
            for c, control in enumerate(controls):
                s = line_crossing(path, control)
                if s is not None:
                    rows.append(i)
                    cols.append(c)
                    s_line.append(s)
        self.actor = np.array(rows, dtype=np.int64)
        self.control = np.array(cols, dtype=np.int64)
        self.s_line = np.array(s_line, dtype=np.float64)
        self.going = np.zeros(len(rows), dtype=bool)  # decided at yellow to go on
        self.served = np.zeros(len(rows), dtype=bool)  # stop signs: stood and found a gap
        self.waited = np.zeros(len(rows))  # seconds stood at the line
        self.priority = priority
        self.centre_s: dict[tuple[int, int], float] = {}  # (actor, junction) -> s of the centre
        centres = {c.junction: c.centre for c in controls}
        for junction, actors in priority.items():
            if junction not in centres:
                continue
            centre = centres[junction]
            for a in actors:
                path = paths[a]
                if path is not None:
                    dist = np.linalg.norm(path.points - centre, axis=1)
                    self.centre_s[(a, junction)] = float(np.argmin(dist) * PATH_STEP)

    def replace_path(self, actor: int, path: Path) -> None:
        """Re-find the lines on ``actor``'s new path (the arc lengths of a detour differ)."""
        for r in np.flatnonzero(self.actor == actor):
            s = line_crossing(path, self.controls[self.control[r]])
            self.s_line[r] = s if s is not None else -1e9

    def demands(
        self, t: float, s: np.ndarray, v: np.ndarray, front: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per pair: the gap from the vehicle's front to its line, and whether the line is an
        obstacle now (vehicles past their line are never stopped by it)."""
        gap = self.s_line - s[self.actor] - front[self.actor]
        stop = np.zeros(len(gap), dtype=bool)
        for r, c in enumerate(self.control):
            if gap[r] < -0.5:
                continue
            control = self.controls[c]
            if control.kind == STOP_SIGN:
                stop[r] = not self.served[r]
                continue
            seen = control.state(t - REACTION_TIME)  # what the driver has reacted to by now
            if seen == GREEN:
                self.going[r] = False
            elif seen == YELLOW and not self.going[r]:
                speed = v[self.actor[r]]
                can_stop = gap[r] > speed**2 / (2 * YELLOW_STOP_DECEL) + 0.5
                self.going[r] = not can_stop
                stop[r] = can_stop
            elif seen == RED:
                stop[r] = not self.going[r]
        return gap, stop

    def update(
        self,
        dt: float,
        s: np.ndarray,
        v: np.ndarray,
        front: np.ndarray,
        v0: np.ndarray,
        accel: float,
    ) -> None:
        """Stop-sign service: stand at the line, then wait for a gap in the crossroad (judged
        with every priority vehicle at full ``accel`` up to its desired speed ``v0``)."""
        gap = self.s_line - s[self.actor] - front[self.actor]
        for r, c in enumerate(self.control):
            control = self.controls[c]
            if control.kind != STOP_SIGN or self.served[r]:
                continue
            if v[self.actor[r]] < STOPPED_SPEED and -0.5 < gap[r] < STOP_ZONE:
                self.waited[r] += dt
            if self.waited[r] >= STOP_SIGN_WAIT and self._crossroad_clear(control, s, v, v0, accel):
                self.served[r] = True

    def _crossroad_clear(
        self, control: StopControl, s: np.ndarray, v: np.ndarray, v0: np.ndarray, accel: float
    ) -> bool:
        for a in self.priority.get(control.junction, []):
            d = self.centre_s[(a, control.junction)] - s[a]
            if -control.square_radius < d < control.square_radius:  # in the square
                return False
            # a slow vehicle may speed up again: the soonest it can be there, not its pace now
            reach = time_to_cover(d, float(v[a]), float(v0[a]), accel)
            if 0.0 < d < 100.0 and reach < GAP_ACCEPTANCE:
                return False
        return True
