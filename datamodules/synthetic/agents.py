"""Traffic simulation: vehicles with IDM car-following along paths, pedestrians, static objects.

Every moving actor follows a :class:`~datamodules.synthetic.roads.Path` by arc length. A vehicle
looks along its own path and treats any actor whose box reaches into its corridor as an obstacle (a
lead car, a crossing pedestrian, cross traffic in a junction), then accelerates by the Intelligent
Driver Model towards ``min(desired speed, curve speed limit)``; a stop line that demands a stop
is not followed like a lead but braked for late, at a constant deceleration
(:mod:`~datamodules.synthetic.driver_model`). Crossing conflicts between vehicles
are settled by a fixed priority (rank) so two cars never wait for each other; everyone yields to
pedestrians. The simulation is vectorised over actors and fully deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datamodules.synthetic.driver_model import (
    IDM_MAX_ACCEL,
    idm_acceleration,
    stop_line_limits,
)
from datamodules.synthetic.maneuvers import GATE_ACCEL, Gate, time_to_cover
from datamodules.synthetic.roads import PATH_EXTENSION, PATH_STEP, Path
from datamodules.synthetic.traffic_control import (
    GREEN,
    REACTION_TIME,
    STOP_SIGN,
    TRAFFIC_LIGHT,
    StopControl,
    StopRules,
)

VEHICLE, PEDESTRIAN, STATIC = 0, 1, 2
LOOKAHEAD_POINTS = 24
LATERAL_ACCEL = 2.2  # m/s^2 allowed in curves
COMFORT_DECEL = 1.6
# a vehicle's corridor: its path from its centre to front + base + per_speed * v metres ahead,
# as wide as the vehicle plus the margin; a box reaching in with a gap above -OVERLAP blocks it
CORRIDOR_BASE = 8.0  # m
CORRIDOR_PER_SPEED = 3.0  # s
CORRIDOR_MARGIN = 0.35  # m either side
CORRIDOR_OVERLAP = 3.0  # m
BRAKE_LIGHT_DECEL = 1.0  # m/s^2: rear lamps light above this deceleration and at a standstill
# the ego's future is bound by an obstacle when it cuts the ego's free-road acceleration by this
BINDING_ACCEL = 0.3  # m/s^2
STANDING_SPEED = 0.1  # m/s: below it a vehicle stands
WHEELBASE_SHARE = 0.6  # of a vehicle's length between its axles
PEDESTRIAN_STEP = 1.0  # m ahead of a walker that must be free of vehicles
PEDESTRIAN_GAP_TIME = 1.5  # s: a walker waits for a vehicle this close in time


@dataclass
class Actor:
    """One simulated object; ``path`` is None for static ones (pose in ``static_pose``)."""

    instance_id: str
    category: str
    size: tuple[float, float, float]  # w, l, h
    kind: int
    path: Path | None = None
    s: float = 0.0
    speed: float = 0.0
    desired_speed: float = 0.0
    rank: float = 0.0  # crossing priority; higher goes first
    front: float | None = None  # distance centre -> front bumper along the path (default l/2)
    events: list[tuple[float, float, float]] = field(default_factory=list)  # (t0, t1, speed factor)
    trigger: tuple[np.ndarray, float] | None = None  # pedestrians: start when ego within radius
    static_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # x, y, yaw
    parked: bool = False
    ignores_signals: bool = False  # runs red lights and stop signs (a scenario's violator)


@dataclass
class ActorState:
    """Positions of all actors at one instant."""

    xy: np.ndarray  # [N, 2]
    yaw: np.ndarray  # [N]
    speed: np.ndarray  # [N]


class Simulation:
    """Steps a fixed set of actors; actor 0 is the ego (a vehicle).

    ``controls`` are the junctions' stop lines, which every vehicle obeys by
    :class:`~datamodules.synthetic.traffic_control.StopRules` (``priority``: the traffic a
    stop sign yields to, by junction); ``gates`` the ego's manoeuvres across other streams
    (:mod:`datamodules.synthetic.maneuvers`), each holding it until the gap is there. After each
    step ``ego_cause`` names what bound the ego's acceleration (a tag such as ``"red_light"``,
    ``"pedestrian"``, ``"lead_braking"``; ``""`` on a free road) and ``accel`` holds every actor's
    acceleration.

    By default the ego drives by its IDM like everyone else. After :meth:`set_ego` its pose and
    speed come from outside (a closed loop's vehicle model) and :meth:`step` leaves them as set;
    everything else is unchanged: the other road users react to it, its stop lines are served
    from its arc length ``s`` along its path, and ``ego_cause`` still names what would bind its
    IDM.
    """

    def __init__(
        self,
        actors: list[Actor],
        controls: list[StopControl] | None = None,
        priority: dict[int, list[int]] | None = None,
        gates: list[Gate] | None = None,
    ) -> None:
        if not actors or actors[0].kind != VEHICLE:
            raise ValueError("Simulation needs the ego vehicle as actor 0")
        self.actors = actors
        paths: list[Path] = []
        self.path_index = np.full(len(actors), -1)
        for i, a in enumerate(actors):
            if a.path is not None:
                self.path_index[i] = len(paths)
                paths.append(a.path)
        n_max = max(len(p.points) for p in paths)
        self.pts = np.zeros((len(paths), n_max, 2))
        self.head = np.zeros((len(paths), n_max))
        self.vlim = np.zeros((len(paths), n_max))
        self.n_pts = np.array([len(p.points) for p in paths])
        for k, p in enumerate(paths):
            n = len(p.points)
            self.pts[k, :n], self.pts[k, n:] = p.points, p.points[-1]
            self.head[k, :n], self.head[k, n:] = p.heading, p.heading[-1]
            self.vlim[k, :n] = p.speed_limit(LATERAL_ACCEL, COMFORT_DECEL, 40.0)
            self.vlim[k, n:] = 0.0
        self.kind = np.array([a.kind for a in actors])
        self.size = np.array([a.size for a in actors], dtype=np.float64)
        self.s = np.array([a.s for a in actors], dtype=np.float64)
        self.v = np.array([a.speed for a in actors], dtype=np.float64)
        self.v0 = np.array([a.desired_speed for a in actors], dtype=np.float64)
        self.rank = np.array([a.rank for a in actors], dtype=np.float64)
        self.front = np.array([a.size[1] / 2 if a.front is None else a.front for a in actors])
        self.started = np.array([a.trigger is None for a in actors])
        self.static = np.array([a.static_pose for a in actors], dtype=np.float64)
        self.vehicles = np.flatnonzero(self.kind == VEHICLE)
        self.walkers = np.flatnonzero(self.kind == PEDESTRIAN)
        self.time = 0.0
        self.controls = list(controls or [])
        vehicle_paths = [a.path if a.kind == VEHICLE else None for a in actors]
        ignores = np.array([a.ignores_signals for a in actors])
        self.rules = StopRules(self.controls, vehicle_paths, ignores, dict(priority or {}))
        self.accel = np.zeros(len(actors))
        self.gates = list(gates or [])
        self.ego_cause = ""
        self.ego_pose: tuple[np.ndarray, float] | None = None  # box centre, yaw (set_ego)

    def _lookup(self, rows: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, heading and speed limit on path ``rows`` at arc length ``s`` (broadcast)."""
        u = np.clip(s / PATH_STEP, 0, self.n_pts[rows] - 1.000001)
        i = u.astype(np.int64)
        f = (u - i)[..., None]
        xy = self.pts[rows, i] * (1 - f) + self.pts[rows, i + 1] * f
        return xy, self.head[rows, i], self.vlim[rows, i]

    def state(self) -> ActorState:
        xy = self.static[:, :2].copy()
        yaw = self.static[:, 2].copy()
        moving = np.flatnonzero(self.path_index >= 0)
        xy[moving], yaw[moving] = self.path_pose(moving, self.s[moving])
        if self.ego_pose is not None:
            xy[0], yaw[0] = self.ego_pose
        return ActorState(xy, yaw, np.where(self.path_index >= 0, self.v, 0.0))

    def set_ego(
        self, centre: np.ndarray, yaw: float, speed: float, s: float, accel: float = 0.0
    ) -> None:
        """Place the ego from outside: its box ``centre`` (x, y), heading, speed, acceleration
        and ``s``, the arc length of its centre along its own path (what its stop lines are
        measured from). From now on :meth:`step` no longer moves it."""
        self.ego_pose = (np.array(centre, dtype=np.float64), float(yaw))
        self.s[0], self.v[0], self.accel[0] = float(s), max(float(speed), 0.0), float(accel)

    def path_pose(self, actors: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Box centre ``[n, 2]`` and heading of moving ``actors`` at arc lengths ``s``.

        A vehicle's axles ride on its path and its box lies along the chord between them, so
        a long vehicle in a tight turn cuts the corner as a real one does instead of swinging
        its ends out of its lane (a walker's "axles" coincide).
        """
        rows = self.path_index[actors]
        axle = np.where(self.kind[actors] == VEHICLE, WHEELBASE_SHARE / 2 * self.size[actors, 1], 0)
        front, _, _ = self._lookup(rows, s + axle)
        rear, heading, _ = self._lookup(rows, s - axle)
        chord = front - rear
        long_enough = np.linalg.norm(chord, axis=1) > 1e-6
        heading = np.where(long_enough, np.arctan2(chord[:, 1], chord[:, 0]), heading)
        return (front + rear) / 2, heading

    def obstacles(self, st: ActorState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per vehicle: free gap to the nearest obstacle in its corridor, that obstacle's speed
        along the vehicle's path and its actor index (inf / 0 / -1 when the corridor is clear)."""
        veh = self.vehicles
        rows = self.path_index[veh]
        reach = self.front[veh] + CORRIDOR_BASE + CORRIDOR_PER_SPEED * self.v[veh]
        d = np.linspace(0.0, 1.0, LOOKAHEAD_POINTS)[None, :] * reach[:, None]  # [V, K]
        q_xy, q_h, _ = self._lookup(rows[:, None], self.s[veh][:, None] + d)
        # candidate pairs: actors close enough to reach the corridor at all
        centre_dist = np.linalg.norm(st.xy[None, :, :] - st.xy[veh][:, None, :], axis=-1)
        close = centre_dist < (reach + 8.0)[:, None]
        close[np.arange(len(veh)), veh] = False  # not oneself
        vi, j = np.nonzero(close)
        best = np.full(len(veh), np.inf)
        lead_v = np.zeros(len(veh))
        blocker = np.full(len(veh), -1)
        if len(vi) == 0:
            return best, lead_v, blocker
        dist = np.linalg.norm(st.xy[j][:, None, :] - q_xy[vi], axis=-1)  # [P, K]
        dpsi = st.yaw[j][:, None] - q_h[vi]
        w, length = self.size[j, 0][:, None], self.size[j, 1][:, None]
        lat_ext = np.abs(length / 2 * np.sin(dpsi)) + np.abs(w / 2 * np.cos(dpsi))
        lon_ext = np.abs(length / 2 * np.cos(dpsi)) + np.abs(w / 2 * np.sin(dpsi))
        hit = dist < self.size[veh[vi], 0][:, None] / 2 + CORRIDOR_MARGIN + lat_ext
        gap = d[vi] - self.front[veh[vi]][:, None] - lon_ext
        # the ego, whatever its rank, is an obstacle to anyone it is close ahead of: a slow
        # ego crossing a junction must not be driven into (two vehicles that block each other
        # both wait: a standstill, never a collision)
        crossing_ok = (self.rank[j] > self.rank[veh[vi]])[:, None] | (
            ((st.speed[j][:, None] > 1.0) | (j == 0)[:, None]) & (gap < 8.0)
        )
        eligible = (self.kind[j] != VEHICLE)[:, None] | (np.cos(dpsi) > 0.7) | crossing_ok
        pair_gap = np.where(hit & eligible & (gap > -CORRIDOR_OVERLAP), gap, np.inf).min(axis=1)
        np.minimum.at(best, vi, pair_gap)
        lead = np.isfinite(pair_gap) & (pair_gap == best[vi])
        along = np.cos(st.yaw[j[lead]] - st.yaw[veh[vi[lead]]])
        lead_v[vi[lead]] = np.maximum(st.speed[j[lead]] * along, 0.0)
        blocker[vi[lead]] = j[lead]
        return best, lead_v, blocker

    def brake_lights(self) -> np.ndarray:
        """Per actor: rear lamps lit (a moving-type vehicle braking or standing)."""
        vehicle = (self.kind == VEHICLE) & (self.path_index >= 0)
        return vehicle & ((self.accel < -BRAKE_LIGHT_DECEL) | (self.v < STANDING_SPEED))

    def ego_line(self, reach: float = 60.0) -> tuple[int, bool]:
        """The next stop line ahead of the ego within ``reach`` metres (index into
        ``controls``, -1 if none) and whether the law demands a stop there now (a red light,
        a yellow the ego stops for, an unserved stop sign; not the reaction time after green)."""
        gap, stop = self.rules.demands(self.time, self.s, self.v, self.front)
        rows = np.flatnonzero((self.rules.actor == 0) & (gap > -0.5) & (gap < reach))
        if len(rows) == 0:
            return -1, False
        r = rows[np.argmin(gap[rows])]
        control = self.controls[self.rules.control[r]]
        # the law, not the driver's reaction: a light that has turned green demands nothing
        lawful = control.kind == STOP_SIGN or control.state(self.time) != GREEN
        return int(self.rules.control[r]), bool(stop[r]) and lawful

    def ego_line_gap(self) -> float:
        """Metres from the ego's front to the nearest line that demands it stop now (inf:
        none): what its driver brakes for, whatever the light shows the cameras."""
        gap, stop = self.rules.demands(self.time, self.s, self.v, self.front)
        mine = stop & (self.rules.actor == 0)
        return float(gap[mine].min()) if mine.any() else float("inf")

    def step(self, dt: float, ego_xy: np.ndarray) -> None:
        st = self.state()
        veh = self.vehicles
        gap, lead_v, blocker = self.obstacles(st)
        line_gap, line_stop = self.rules.demands(self.time, self.s, self.v, self.front)
        slot = np.full(len(self.actors), -1)
        slot[veh] = np.arange(len(veh))
        line_of = np.full(len(veh), -1)
        to_line = np.full(len(veh), np.inf)  # the nearest line that demands a stop
        for r in np.flatnonzero(line_stop):
            n = slot[self.rules.actor[r]]
            if line_gap[r] < to_line[n]:
                to_line[n], line_of[n] = line_gap[r], r
        gate_tag = self._hold_at_gates(gap, lead_v, blocker, line_stop)
        _, _, vlim = self._lookup(self.path_index[veh], self.s[veh])
        factor = np.ones(len(veh))
        for n, i in enumerate(veh):
            for t0, t1, f in self.actors[i].events:
                if t0 <= self.time < t1:
                    factor[n] = f
        v = self.v[veh]
        line_cap, line_acc = stop_line_limits(v, to_line, dt)
        v_road = np.minimum(self.v0[veh] * factor, vlim)
        # the cap only paces an approach below it; above it the line's own braking rules
        v_des = np.maximum(np.minimum(v_road, np.maximum(line_cap, v)), 0.05)
        v_road = np.maximum(v_road, 0.05)
        acc = np.minimum(idm_acceleration(v, v_des, gap, lead_v), line_acc)
        # only the ego's cause is recorded: does its line, not the road or a lead, bind it?
        unlined = idm_acceleration(v[:1], v_road[:1], gap[:1], lead_v[:1])[0]
        ego_by_line = bool(line_of[0] >= 0 and acc[0] < unlined - 1e-9)
        free = idm_acceleration(v[:1], v_road[:1], np.full(1, np.inf), np.zeros(1))[0]
        self.ego_cause = ""
        bound = np.isfinite(gap[0]) or ego_by_line
        if free - acc[0] > BINDING_ACCEL or (v[0] < STANDING_SPEED and bound):
            line = int(line_of[0]) if ego_by_line else -1
            self.ego_cause = gate_tag or self._cause(st, int(blocker[0]), line)
        if not self.ego_cause:  # driving through a manoeuvre the cameras decided
            for g in self.gates:
                if g.zone[0] <= self.s[0] <= g.s_clear:
                    self.ego_cause = g.tag
        new_v = np.maximum(v + acc * dt, 0.0)
        held = (self.s[0], self.v[0], self.accel[0])
        self.accel[veh] = (new_v - v) / dt
        self.s[veh] += (v + new_v) / 2 * dt
        self.v[veh] = new_v
        if self.ego_pose is not None:  # moved from outside (set_ego), not by its IDM
            self.s[0], self.v[0], self.accel[0] = held
        self.rules.update(dt, self.s, self.v, self.front, self.v0, IDM_MAX_ACCEL)
        walk = self.walkers
        if len(walk):
            for i in walk[~self.started[walk]]:
                centre, radius = self.actors[i].trigger  # type: ignore[misc]
                if np.linalg.norm(ego_xy - centre) < radius:
                    self.started[i] = True
            rows = self.path_index[walk]
            end = (self.n_pts[rows] - 1) * PATH_STEP - PATH_EXTENSION  # stop where the path ends
            going = self.started[walk] & (self.s[walk] < end) & ~self._vehicle_ahead(st, walk)
            self.v[walk] = np.where(going, self.v0[walk], 0.0)
            self.s[walk] += self.v[walk] * dt
        self.time += dt

    def _hold_at_gates(
        self, gap: np.ndarray, lead_v: np.ndarray, blocker: np.ndarray, line_stop: np.ndarray
    ) -> str:
        """Opens the ego's gates it is close enough to decide at and finds the gap for; a gate
        it must wait at becomes a standing obstacle for its IDM (slot 0 of ``gap``), and its
        tag is returned if it binds."""
        held = ""
        for g in self.gates:
            g_gap = g.s_gate - self.s[0] - self.front[0]
            # a gap judged on the move is judged again after a stop short of clearing the
            # stretch (a red light or a queue held the ego; the streams moved on meanwhile)
            stopped = self.v[0] < STANDING_SPEED and self.s[0] < g.s_clear
            if g.open:
                if not stopped:
                    continue
                g.open = False
            if g_gap < -0.5 and not stopped:  # driven past it from outside (a closed loop's ego)
                g.open = True
                continue
            g_gap = max(g_gap, 0.0)  # stopped past the gate: it waits where it stands
            if not g.decides(g_gap, self.v0[0]):
                continue  # too far to tell: the ego drives on
            if g.clear(
                self._ego_gate_times(g),
                self.s,
                self.v,
                self.v0,
                self.front,
                self.size[:, 1],
                *self._red_release(line_stop),
                IDM_MAX_ACCEL,
            ):
                g.open = True
                continue
            if g_gap < gap[0]:
                gap[0], lead_v[0], blocker[0], held = g_gap, 0.0, -1, g.tag
        return held

    def _ego_gate_times(self, gate: Gate) -> tuple[float, float]:
        """Seconds the ego needs from now to enter and to clear ``gate``'s stretch, pulling out
        at ``GATE_ACCEL`` up to the lower of its desired speed and the curves' limits."""
        grid = np.arange(self.s[0], max(gate.s_clear, self.s[0]) + PATH_STEP, PATH_STEP)
        _, _, vlim = self._lookup(np.full(len(grid), self.path_index[0]), grid)
        top = min(float(self.v0[0]), float(vlim.min()))
        v = float(self.v[0])
        enter = time_to_cover(gate.s_enter - self.s[0] - self.front[0], v, top, GATE_ACCEL)
        return enter, time_to_cover(gate.s_clear - self.s[0], v, top, GATE_ACCEL)

    def _red_release(self, line_stop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per actor: seconds the nearest red light ahead still holds it (until green plus the
        drivers' reaction time; 0 for those no light holds) and the arc length of its line."""
        release = np.zeros(len(self.actors))
        at = np.full(len(self.actors), np.inf)
        for r in np.flatnonzero(line_stop):
            control = self.controls[self.rules.control[r]]
            a = self.rules.actor[r]
            if (
                control.kind != TRAFFIC_LIGHT
                or control.plan is None
                or self.rules.s_line[r] > at[a]
            ):
                continue
            green = control.plan.next_change(control.group, self.time, GREEN)
            release[a], at[a] = green - self.time + REACTION_TIME, self.rules.s_line[r]
        return release, at

    def _vehicle_ahead(self, st: ActorState, walk: np.ndarray) -> np.ndarray:
        """Per walker: a vehicle fills the step ahead of it or will within
        ``PEDESTRIAN_GAP_TIME``, so it waits instead of walking into the vehicle's side or
        stepping out in front of it."""
        veh = self.vehicles
        heading = np.stack([np.cos(st.yaw[walk]), np.sin(st.yaw[walk])], axis=-1)
        ahead = st.xy[walk] + PEDESTRIAN_STEP * heading  # [W, 2]
        rel = ahead[:, None, :] - st.xy[veh][None]  # [W, V, 2]
        c, s = np.cos(st.yaw[veh]), np.sin(st.yaw[veh])
        lon = rel[..., 0] * c + rel[..., 1] * s
        lat = -rel[..., 0] * s + rel[..., 1] * c
        half_w, half_l = self.size[veh, 0] / 2 + 0.4, self.size[veh, 1] / 2 + 0.4
        reach = half_l + self.v[veh] * PEDESTRIAN_GAP_TIME
        return ((np.abs(lat) < half_w) & (lon > -half_l) & (lon < reach)).any(axis=1)

    def _cause(self, st: ActorState, blocker: int, line: int) -> str:
        """The tag of what binds the ego: a stop line (by what it shows) or an actor."""
        if line >= 0:
            control = self.controls[self.rules.control[line]]
            if control.kind == STOP_SIGN:
                return "stop_sign"
            return f"{control.state(self.time)}_light"  # green: reacting to the change
        if blocker < 0:
            return "curve"
        actor = self.actors[blocker]
        if actor.kind == PEDESTRIAN:
            return "pedestrian"
        if actor.kind == STATIC:
            return "static_obstacle"
        if np.cos(st.yaw[blocker] - st.yaw[0]) < 0.7:
            return "red_light_runner" if actor.ignores_signals else "crossing_vehicle"
        return "lead_braking" if self.accel[blocker] < -BRAKE_LIGHT_DECEL else "lead_vehicle"
