"""Which of the ego's contacts count as collision infractions, and of which kind.

Two boxes touch for several steps in one crash, and a car that stands still while another drives
into it is not at fault; Bench2Drive's ``CollisionTest`` (``scenario_runner/srunner/
scenariomanager/scenarioatomics/atomic_criteria.py``, ``_count_collisions`` and ``update``) turns
CARLA's contact stream into penalised events by three rules, which this module follows:

* a contact with the same actor as the last counted collision is not new for ``MAX_ID_TIME``
  (5 s) after it;
* any contact within ``COLLISION_RADIUS`` (5 m) of where the ego was at the last counted
  collision is not new, until the ego has moved farther away than that;
* a contact while the ego is slower than ``EPSILON`` (0.1 m/s) is not the ego's fault.

The kind is the other party's: a static object or the layout, a vehicle, a pedestrian (CARLA's
``static``/``traffic``, ``vehicle``, ``walker`` type ids); other kinds (a bicycle is a vehicle in
CARLA) are the simulator's to map. Detecting the contact (box overlap) is the simulator's.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ma2t_pl.closed_loop.scoring import Infraction, InfractionKind

COLLISION_RADIUS = 5.0  # m
MAX_ID_TIME = 5.0  # s
EPSILON = 0.1  # m/s

KINDS: dict[str, InfractionKind] = {
    "static": InfractionKind.COLLISION_LAYOUT,
    "vehicle": InfractionKind.COLLISION_VEHICLE,
    "pedestrian": InfractionKind.COLLISION_PEDESTRIAN,
}


class CollisionFilter:
    """Bench2Drive's collision counting for one ego on one route."""

    def __init__(self) -> None:
        self._last_id: str | None = None
        self._last_time: float | None = None
        self._last_position: np.ndarray | None = None

    def step(
        self,
        time: float,
        ego_position: np.ndarray,
        ego_speed: float,
        contacts: Iterable[tuple[str | None, str]],
    ) -> list[Infraction]:
        """The infractions among this step's ``contacts`` ``(other actor id, kind)``.

        ``kind`` is one of :data:`KINDS`; ``ego_position`` the ego's world x, y (its box centre,
        CARLA's actor location), ``time`` seconds since the route's start. Call it every step,
        with or without contacts: the memory of the last collision fades with time and distance.
        """
        ego_position = np.asarray(ego_position, dtype=np.float64)
        # CollisionTest.update: forget the last collision's place and actor once far or old.
        if (
            self._last_position is not None
            and np.linalg.norm(ego_position - self._last_position) > COLLISION_RADIUS
        ):
            self._last_position = None
        if (
            self._last_id is not None
            and self._last_time is not None
            and time - self._last_time > MAX_ID_TIME
        ):
            self._last_id = None
        events = []
        for other, kind in contacts:
            if kind not in KINDS:
                raise ValueError(f"unknown collision kind {kind!r}; expected one of {list(KINDS)}")
            if other is not None and other == self._last_id:
                continue
            if self._last_position is not None:
                continue  # within COLLISION_RADIUS of the last one, as just checked above
            if ego_speed < EPSILON:
                continue
            self._last_time = time
            self._last_position = ego_position.copy()
            if other is not None:
                self._last_id = other
            events.append(
                Infraction(
                    kind=KINDS[kind],
                    time=float(time),
                    position=(float(ego_position[0]), float(ego_position[1])),
                    other_actor=other,
                )
            )
        return events
