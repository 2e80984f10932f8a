"""Manoeuvres across another traffic stream: the path the ego takes, where it waits, when it goes.

A manoeuvre is a stretch of the ego's path that enters lanes other traffic drives in: pulling
out round an obstacle into the neighbouring or the oncoming lane, leaving a parking place into
the flow, turning left across oncoming traffic. Its :class:`Gate` stands where the stretch
begins. Until the gate opens it is a standing obstacle to the ego's IDM, like a stop line; it
opens once the ego is close enough to decide and every vehicle of the conflicting
streams is either past the stretch or would reach it no sooner than ``TIME_MARGIN`` after the
ego has cleared it, on its earliest possible arrival (full acceleration up to its desired
speed; a vehicle held by a red light from the moment the light turns green). Gap acceptance of
this kind is how drivers pull out: committed once started, never half-way into a stream. A gap
judged on the move is judged again whenever the ego comes to a stop before it has cleared the
stretch (a red light or a queue held it while the streams moved on).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datamodules.synthetic.roads import PATH_EXTENSION, PATH_STEP, Path, resample

SHIFT_LENGTH = 16.0  # m over which a path moves across one lane
TIME_MARGIN = 2.5  # s between the ego clearing a stretch and the next vehicle reaching it
GATE_ACCEL = 1.2  # m/s^2: the ego's pull-out acceleration the gate plans with (below the IDM's)
DECISION_DECEL = 2.5  # m/s^2: the gate decides once the ego could still stop before it
LANE_CONFLICT_RADIUS = 2.6  # m between centrelines at which two vehicles' boxes can touch
MIN_VEHICLE_SPEED = 0.5  # m/s: no vehicle is taken to arrive slower than this
FOLLOW_HEADWAY = 2.0  # s behind the ego's entry for a vehicle of the lane it merges into
LEAD_GAP = 12.0  # m ahead of the ego's entry for a vehicle it then follows


def _right_normal(heading: np.ndarray) -> np.ndarray:
    return np.stack([np.sin(heading), -np.cos(heading)], axis=-1)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    """0 -> 1 over ``u`` in [0, 1] with zero slope at both ends (half a cosine)."""
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(u, 0.0, 1.0))


def lateral_offset(base: Path, target: Path, k: np.ndarray) -> np.ndarray:
    """Signed distance (right positive) from ``base``'s points ``k`` to ``target``, measured along
    ``base``'s normal: the offset between two parallel lanes, whatever the road's curvature."""
    pts = base.points[k]
    nearest = target.points[
        np.argmin(np.linalg.norm(target.points[None] - pts[:, None], axis=-1), axis=1)
    ]
    return np.einsum("ij,ij->i", nearest - pts, _right_normal(base.heading[k]))


def shifted_path(
    base: Path, target: Path, s_out: float, s_back: float | None, length: float = SHIFT_LENGTH
) -> Path:
    """``base`` up to arc length ``s_out``, then over ``length`` metres across onto ``target``.

    With ``s_back`` the path runs abreast of ``target`` until ``s_back`` (``base``'s arc length)
    and returns onto ``base`` over ``length`` metres; without, it follows ``target`` to its end.
    Up to ``s_out`` the points are ``base``'s own, so an actor keeps its arc length when it is
    handed the new path.
    """
    k0 = int(round(s_out / PATH_STEP))
    if s_back is None:
        k1 = k0 + int(round(length / PATH_STEP))
    else:
        k1 = int(round((s_back + length) / PATH_STEP))
    if not 0 < k0 < k1 < len(base.points) - 1:
        raise ValueError(f"a shift from s={s_out} m does not fit a {base.length:.0f} m path")
    k = np.arange(k0, k1 + 1)
    offset = np.full(len(k), float(np.median(lateral_offset(base, target, k))))
    u = (k - k0) * PATH_STEP
    weight = _smoothstep(u / length)
    if s_back is not None:
        weight = weight * (1.0 - _smoothstep((u - (s_back - s_out)) / length))
    middle = base.points[k] + (weight * offset)[:, None] * _right_normal(base.heading[k])
    if s_back is None:
        last = np.argmin(np.linalg.norm(target.points - middle[-1], axis=1))
        rest, rest_piece = target.points[last + 1 :], target.piece[last + 1 :]
    else:
        rest, rest_piece = base.points[k1 + 1 :], base.piece[k1 + 1 :]
    tail = resample(np.concatenate([middle, rest]), np.concatenate([base.piece[k], rest_piece]))
    skip = int(round(PATH_EXTENSION / PATH_STEP))  # resample's own run-in before ``middle``
    points = np.concatenate([base.points[:k0], tail.points[skip:]])
    piece = np.concatenate([base.piece[:k0], tail.piece[skip:]])
    diff = np.gradient(points, axis=0)
    return Path(points, np.arctan2(diff[:, 1], diff[:, 0]), piece)


def conflict_interval(
    path: Path, zone: np.ndarray, radius: float = LANE_CONFLICT_RADIUS
) -> tuple[float, float] | None:
    """The arc lengths along ``path`` within ``radius`` of the ``zone`` points, or None."""
    if len(zone) == 0:
        return None
    dist = np.linalg.norm(path.points[:, None] - zone[None], axis=-1).min(axis=1)
    inside = np.flatnonzero(dist < radius)
    if len(inside) == 0:
        return None
    return float(inside[0] * PATH_STEP), float(inside[-1] * PATH_STEP)


def time_to_cover(distance: float, speed: float, top_speed: float, accel: float) -> float:
    """Seconds to cover ``distance`` from ``speed``, accelerating at ``accel`` up to
    ``top_speed`` and holding it (already faster: holding the current speed)."""
    if distance <= 0.0:
        return 0.0
    v, top = max(speed, 0.0), max(top_speed, speed, MIN_VEHICLE_SPEED)
    ramp_time = (top - v) / accel
    ramp_distance = (v + top) / 2 * ramp_time
    if distance <= ramp_distance:
        return float((-v + np.sqrt(v * v + 2 * accel * distance)) / accel)
    return float(ramp_time + (distance - ramp_distance) / top)


@dataclass
class Conflict:
    """A vehicle whose path crosses a gate's stretch between arc lengths ``enter`` and ``leave``
    of its own path; ``along``: it drives the ego's way there (the ego merges into its lane
    rather than across it)."""

    actor: int
    enter: float
    leave: float
    along: bool = False


@dataclass
class Gate:
    """Where the ego waits before a manoeuvre (its front at ``s_gate``), the stretch of its path
    the manoeuvre takes (its centre between ``zone[0]`` and ``zone[1]``; it enters the other
    stream at ``s_enter`` and has cleared it once its centre passes ``s_clear``), the traffic
    it must let by, and the cause tag of the wait.

    Traffic it crosses or meets head-on must keep off the whole stretch until the ego is out
    of it; traffic whose lane it merges into only needs to come by no sooner than
    ``FOLLOW_HEADWAY`` after the ego has entered, or be ``LEAD_GAP`` ahead of where it enters
    (then it is the ego's new lead, which its IDM follows).
    """

    tag: str
    s_gate: float
    s_clear: float
    zone: tuple[float, float]
    conflicts: list[Conflict] = field(default_factory=list)
    open: bool = False
    s_enter: float = 0.0  # the first point of the ego's path another stream comes near

    def decides(self, gap: float, desired_speed: float) -> bool:
        """The ego is close enough to the gate, ``gap`` metres ahead of its front, to commit:
        from its desired speed it could still stop there."""
        return gap < desired_speed**2 / (2 * DECISION_DECEL) + 3.0

    def clear(
        self,
        ego_times: tuple[float, float],
        s: np.ndarray,
        v: np.ndarray,
        v_des: np.ndarray,
        front: np.ndarray,
        length: np.ndarray,
        release: np.ndarray,
        release_at: np.ndarray,
        accel: float,
    ) -> bool:
        """No conflicting vehicle is in the stretch or reaches it within the ego's time to
        clear it (to enter it, for traffic it merges with; ``ego_times``) plus
        ``TIME_MARGIN``, accelerating at ``accel`` at most;
        ``release[j]`` is how long a red light at arc length ``release_at[j]`` of its path
        still holds vehicle ``j`` (0: none does), before which it cannot pass that line, let
        alone reach a stretch beyond it."""
        enter_time, clear_time = ego_times
        for c in self.conflicts:
            j = c.actor
            head, tail = s[j] + front[j], s[j] + front[j] - length[j]
            if tail > (c.enter + LEAD_GAP if c.along else c.leave):
                continue  # past the stretch, or far enough ahead to follow
            if head >= c.enter:
                return False  # in it
            needed = enter_time + FOLLOW_HEADWAY if c.along else clear_time
            arrive = time_to_cover(c.enter - head, v[j], v_des[j], accel)
            if release_at[j] <= c.enter:
                arrive = max(arrive, release[j])
            if arrive < needed + TIME_MARGIN:
                return False
        return True


def gate_for(
    tag: str,
    ego_path: Path,
    zone: tuple[float, float],
    streams: list[tuple[int, Path]],
    ego_rear: float,
    radius: float = LANE_CONFLICT_RADIUS,
    min_offset: float | None = None,
    base: Path | None = None,
    s_gate: float | None = None,
) -> Gate:
    """The gate of a manoeuvre over arc lengths ``zone`` of ``ego_path``.

    The vehicles of ``streams`` (actor index, path) whose paths come within ``radius`` of the
    zone's points conflict with it; with ``base``, only the zone's points at least
    ``min_offset`` metres off that lane count (the ego's own lane's traffic is its lead or
    follower, not a stream it enters). The ego waits with its front at ``s_gate``, by default
    just before the first of its points a stream comes near, and has cleared the manoeuvre once
    its rear is past the last of them.
    """
    k = np.arange(int(zone[0] / PATH_STEP), int(zone[1] / PATH_STEP) + 1)
    if base is not None and min_offset is not None:
        k = k[np.abs(lateral_offset(ego_path, base, k)) >= min_offset]
    points = ego_path.points[k]
    conflicts, first, last = [], np.inf, -np.inf
    for actor, path in streams:
        span = conflict_interval(path, points, radius)
        if span is None:
            continue
        dist = np.linalg.norm(points[:, None] - path.points[None], axis=-1)
        near_rows = np.flatnonzero(dist.min(axis=1) < radius)
        theirs = int(span[0] / PATH_STEP)
        mine = near_rows[np.argmin(dist[near_rows, theirs])]
        along = float(np.cos(path.heading[theirs] - ego_path.heading[k[mine]])) > 0.5
        conflicts.append(Conflict(actor, *span, along=along))
        near = k[near_rows] * PATH_STEP
        first, last = min(first, float(near.min())), max(last, float(near.max()))
    if not np.isfinite(first):  # no stream reaches the stretch: the zone itself bounds it
        first, last = float(k[0] * PATH_STEP), float(k[-1] * PATH_STEP)
    gate = first - 1.0 if s_gate is None else s_gate
    return Gate(tag, gate, last + ego_rear, zone, conflicts, s_enter=first)
