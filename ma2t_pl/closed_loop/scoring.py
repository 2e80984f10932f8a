"""Bench2Drive's closed-loop scores, from per-route results.

The paper's closed-loop table is Bench2Drive's (driving score, success rate, five abilities), so
these follow its three files rather than a reading of its paper:

* ``leaderboard/leaderboard/utils/statistics_manager.py``, ``compute_route_statistics``: the
  route score, completion x the product of one penalty factor per infraction
  (:data:`PENALTIES`) x ``1 - outside_route_percent / 100``; and
  ``compute_global_statistics``: the infractions per km driven.
* ``tools/merge_route_json.py``: the driving score and the success rate over all expected routes,
  a missing route counting as 0 and as a failure.
* ``tools/ability_benchmark.py``: success (route completed and no infraction other than the
  minimum speed), per-ability success rates over the routes that ran, and the traffic-sign rule.

Completion and the off-route share are percentages (0-100) as Bench2Drive stores them; scores are
0-100, success and ability rates fractions (0-1), as its ``merged.json`` and ``*_ability.json``.
``docs/closed_loop.md`` has every formula and where it departs from those files.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from enum import Enum

from datamodules.spec import ABILITIES

ROUND_DIGITS_SCORE = 6  # statistics_manager.py rounds every route score to 6 digits
JUNCTION_MARGIN_M = 8.0  # ability_benchmark.py: ``count + 8`` waypoints of 1 m past the junction
TRAFFIC_SIGNS = "traffic_signs"


class InfractionKind(str, Enum):
    """Bench2Drive's infraction names (``PENALTY_NAME_DICT`` keys of a route record, and its
    ``route_timeout``). Going outside the route lanes is not an event here but a share of the
    route, :attr:`RouteResult.outside_route_percent`, as Bench2Drive keeps one running event."""

    COLLISION_PEDESTRIAN = "collisions_pedestrian"
    COLLISION_VEHICLE = "collisions_vehicle"
    COLLISION_LAYOUT = "collisions_layout"  # static objects and the road layout
    RED_LIGHT = "red_light"
    STOP_SIGN = "stop_infraction"
    SCENARIO_TIMEOUT = "scenario_timeouts"
    YIELD_EMERGENCY_VEHICLE = "yield_emergency_vehicle_infractions"
    MIN_SPEED = "min_speed_infractions"  # recorded, never penalised ('unused')
    ROUTE_DEVIATION = "route_dev"  # ends the route; no factor
    VEHICLE_BLOCKED = "vehicle_blocked"  # ends the route; no factor
    ROUTE_TIMEOUT = "route_timeout"  # ends the route; no factor


# statistics_manager.py PENALTY_VALUE_DICT: each event multiplies the penalty by its factor.
PENALTIES: dict[InfractionKind, float] = {
    InfractionKind.COLLISION_PEDESTRIAN: 0.5,
    InfractionKind.COLLISION_VEHICLE: 0.6,
    InfractionKind.COLLISION_LAYOUT: 0.65,
    InfractionKind.RED_LIGHT: 0.7,
    InfractionKind.STOP_SIGN: 0.8,
    InfractionKind.SCENARIO_TIMEOUT: 0.7,
    InfractionKind.YIELD_EMERGENCY_VEHICLE: 0.7,
}
OUTSIDE_ROUTE_LANES = "outside_route_lanes"  # Bench2Drive's name for the off-route share


@dataclass(frozen=True)
class Infraction:
    """One infraction event: what, when (s since the route's start), where, against whom."""

    kind: InfractionKind
    time: float
    position: tuple[float, float]  # the ego's world x, y when it happened
    other_actor: str | None = None  # the other party's actor id, None for a rule infraction

    def to_dict(self) -> dict:
        return {
            "kind": self.kind.value,
            "time": self.time,
            "position": list(self.position),
            "other_actor": self.other_actor,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Infraction:
        return cls(
            kind=InfractionKind(d["kind"]),
            time=float(d["time"]),
            position=(float(d["position"][0]), float(d["position"][1])),
            other_actor=d.get("other_actor"),
        )


@dataclass(frozen=True)
class RouteResult:
    """What a closed-loop run of one route gives: enough to score it as Bench2Drive does.

    ``completion``: Bench2Drive's ``RouteCompletionTest`` value, the share of the route passed,
    0-100, set to 100 when the car ends within reach of the goal
    (:class:`~ma2t_pl.closed_loop.progress.RouteProgress`). ``outside_route_percent``: the share
    of the route distance driven that was driven outside the route's lanes, 0-100
    (``OutsideRouteLanesTest``), ``outside_route_m`` the same in metres.
    ``first_junction_m``: the distance along the route to its first junction, needed by the
    traffic-sign rule of routes with that ability.
    """

    route_id: str
    abilities: tuple[str, ...]
    length_m: float
    completion: float
    infractions: tuple[Infraction, ...] = ()
    outside_route_percent: float = 0.0
    outside_route_m: float = 0.0
    first_junction_m: float | None = None
    scenario: str = ""
    duration_s: float = 0.0
    extra: dict = field(default_factory=dict)  # anything else a run records (seed, attack, ...)

    def __post_init__(self) -> None:
        unknown = set(self.abilities) - set(ABILITIES)
        if unknown:
            raise ValueError(f"route {self.route_id}: unknown abilities {sorted(unknown)}")
        if not 0.0 <= self.completion <= 100.0:
            raise ValueError(f"route {self.route_id}: completion {self.completion} not in 0-100")
        if not 0.0 <= self.outside_route_percent <= 100.0:
            raise ValueError(f"route {self.route_id}: outside_route_percent not in 0-100")
        if self.length_m <= 0.0:
            raise ValueError(f"route {self.route_id}: length_m must be positive")

    def count(self, kind: InfractionKind) -> int:
        """How many infractions of ``kind`` the route had."""
        return sum(1 for i in self.infractions if i.kind == kind)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["abilities"] = list(self.abilities)
        d["infractions"] = [i.to_dict() for i in self.infractions]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> RouteResult:
        d = dict(d)
        d["abilities"] = tuple(d["abilities"])
        d["infractions"] = tuple(Infraction.from_dict(i) for i in d.get("infractions", ()))
        return cls(**d)


def infraction_penalty(result: RouteResult) -> float:
    """The product of every infraction's factor and the off-route factor (``score_penalty``).

    Bench2Drive's ``OUTSIDE_ROUTE_LANES_INFRACTION: [0, 'increases']`` multiplies the penalty by
    ``1 - (1 - 0) * percent / 100``: the route driven outside its lanes earns no completion.
    """
    penalty = 1.0
    for infraction in result.infractions:
        penalty *= PENALTIES.get(infraction.kind, 1.0)
    penalty *= 1.0 - result.outside_route_percent / 100.0
    return penalty


def route_score(result: RouteResult) -> float:
    """``max(completion x penalty, 0)``, 0-100, rounded as Bench2Drive (``score_composed``)."""
    return round(max(result.completion * infraction_penalty(result), 0.0), ROUND_DIGITS_SCORE)


def has_infraction(result: RouteResult) -> bool:
    """Whether the route had any infraction but the minimum speed (``get_infraction_status``).

    Driving outside the route lanes at all counts: Bench2Drive's record lists it as soon as the
    outside distance is above zero.
    """
    if result.outside_route_m > 0.0 or result.outside_route_percent > 0.0:
        return True
    return any(i.kind != InfractionKind.MIN_SPEED for i in result.infractions)


def is_success(result: RouteResult) -> bool:
    """Completed (``completion >= 100``: status 'Completed' or 'Perfect') with no infraction."""
    return result.completion >= 100.0 and not has_infraction(result)


def _total(results: Sequence[RouteResult], total_routes: int | None) -> int:
    ids = [r.route_id for r in results]
    if len(set(ids)) != len(ids):
        raise ValueError("two results for the same route id")
    total = len(results) if total_routes is None else total_routes
    if total < len(results):
        raise ValueError(f"{len(results)} results but total_routes = {total}")
    if total == 0:
        raise ValueError("no routes to score")
    return total


def driving_score(results: Sequence[RouteResult], total_routes: int | None = None) -> float:
    """Mean route score over ``total_routes`` routes (default: the results), missing ones 0.

    As ``merge_route_json.py``'s ``sum(score_composed) / 220``: a route that crashed or never ran
    scores nothing rather than leaving the mean.
    """
    total = _total(results, total_routes)
    return sum(route_score(r) for r in results) / total


def success_rate(results: Sequence[RouteResult], total_routes: int | None = None) -> float:
    """Successful routes over ``total_routes`` (default: the results), 0-1, missing ones failed."""
    total = _total(results, total_routes)
    return sum(1 for r in results if is_success(r)) / total


def passes_traffic_signs(result: RouteResult) -> bool:
    """Bench2Drive's second chance for a failed traffic-sign route.

    ``ability_benchmark.py`` counts a failed route of a traffic-sign scenario as a traffic-sign
    success when its completion is beyond its first junction plus 8 m (``count + 8`` waypoints of
    1 m over the route's waypoints) and it has no red-light and no stop-sign infraction anywhere
    on the route: it crossed the junction obeying the signs and failed for another reason.
    """
    if result.first_junction_m is None:
        # ability_benchmark.py raises "No junction found in route" here.
        raise ValueError(f"traffic-sign route {result.route_id} has no first_junction_m")
    junction_share = (result.first_junction_m + JUNCTION_MARGIN_M) / result.length_m
    return (
        result.completion / 100.0 > junction_share
        and result.count(InfractionKind.RED_LIGHT) == 0
        and result.count(InfractionKind.STOP_SIGN) == 0
    )


def ability_rates(results: Iterable[RouteResult]) -> dict[str, float | None]:
    """Success rate per ability over the routes that ran, 0-1, and their ``mean``.

    A route counts towards every ability it has. A failed traffic-sign route may still count as a
    traffic-sign success (:func:`passes_traffic_signs`). Routes that did not run are left out, as
    ``ability_benchmark.py`` lists them as crashed. An ability without routes is ``None`` (where
    Bench2Drive would divide by zero) and the mean is over the abilities with routes.
    """
    wins = dict.fromkeys(ABILITIES, 0)
    runs = dict.fromkeys(ABILITIES, 0)
    for r in results:
        ok = is_success(r)
        for ability in r.abilities:
            runs[ability] += 1
            wins[ability] += ok
        if TRAFFIC_SIGNS in r.abilities and not ok and passes_traffic_signs(r):
            wins[TRAFFIC_SIGNS] += 1
    rates: dict[str, float | None] = {
        a: (wins[a] / runs[a] if runs[a] else None) for a in ABILITIES
    }
    defined = [v for v in rates.values() if v is not None]
    rates["mean"] = sum(defined) / len(defined) if defined else None
    return rates


def km_driven(results: Iterable[RouteResult]) -> float:
    """Route km completed: ``sum(length / 1000 x completion / 100)``, at least 0.001."""
    return max(sum(r.length_m / 1000.0 * r.completion / 100.0 for r in results), 0.001)


def infractions_per_km(results: Sequence[RouteResult]) -> dict[str, float]:
    """Each infraction kind's count per km of route completed (``compute_global_statistics``).

    ``outside_route_lanes`` is, as in Bench2Drive, the total km driven outside the route's lanes,
    not a rate.
    """
    km = km_driven(results)
    out = {k.value: sum(r.count(k) for r in results) / km for k in InfractionKind}
    out[OUTSIDE_ROUTE_LANES] = sum(r.outside_route_m for r in results) / 1000.0
    return out


def summary(results: Sequence[RouteResult], total_routes: int | None = None) -> dict:
    """Every score of a set of routes, JSON-ready: what a closed-loop table is made from."""
    return {
        "driving_score": driving_score(results, total_routes),
        "success_rate": success_rate(results, total_routes),
        "route_completion": sum(r.completion for r in results) / _total(results, total_routes),
        "infraction_penalty": sum(infraction_penalty(r) for r in results)
        / _total(results, total_routes),
        "abilities": ability_rates(results),
        "infractions_per_km": infractions_per_km(results),
        "km_driven": km_driven(results),
        "routes_run": len(results),
        "routes_expected": _total(results, total_routes),
    }


def results_to_json(results: Sequence[RouteResult]) -> str:
    """The results as a JSON document (``{"routes": [...]}``), keys sorted, stable across runs."""
    for r in results:
        for value in (r.completion, r.length_m, r.outside_route_percent, r.outside_route_m):
            if not math.isfinite(value):
                raise ValueError(f"route {r.route_id}: non-finite value {value}")
    return json.dumps({"routes": [r.to_dict() for r in results]}, indent=2, sort_keys=True)


def results_from_json(text: str) -> list[RouteResult]:
    """The results :func:`results_to_json` wrote."""
    return [RouteResult.from_dict(d) for d in json.loads(text)["routes"]]


# statistics_manager.py: the events that end a route and its failure message; a deviation or a
# blockage overwrites the timeout's message there, so they come first here.
_FAILURES = (
    (InfractionKind.ROUTE_DEVIATION, "Agent deviated from the route"),
    (InfractionKind.VEHICLE_BLOCKED, "Agent got blocked"),
    (InfractionKind.ROUTE_TIMEOUT, "Agent timed out"),
)


def bench2drive_record(result: RouteResult, index: int) -> dict:
    """The route as a record of Bench2Drive's results file (``RouteRecord.to_json``).

    So that Bench2Drive's own ``tools/merge_route_json.py`` can read our results. Its tools parse
    ``route_id`` as ``RouteScenario_<id>_rep0`` with an integer ``<id>``; the infraction messages
    carry our event times and positions instead of CARLA's wording, except the off-route one,
    whose ninth word Bench2Drive parses as metres.
    """
    infractions: dict[str, list[str]] = {k.value: [] for k in InfractionKind}
    infractions[OUTSIDE_ROUTE_LANES] = []
    for i in result.infractions:
        infractions[i.kind.value].append(
            f"{i.kind.value} at t={i.time:.2f} s (x={i.position[0]:.3f}, y={i.position[1]:.3f})"
            + (f" against {i.other_actor}" if i.other_actor else "")
        )
    if result.outside_route_m > 0.0 or result.outside_route_percent > 0.0:
        infractions[OUTSIDE_ROUTE_LANES].append(
            f"Agent went outside its route lanes for about {round(result.outside_route_m, 3)} "
            f"meters ({round(result.outside_route_percent, 2)}% of the completed route)"
        )
    num = sum(len(v) for v in infractions.values())
    if result.completion >= 100.0:
        status = "Completed" if num > 0 else "Perfect"
    else:
        status = "Failed"
        for kind, message in _FAILURES:
            if result.count(kind):
                status += " - " + message
                break
    return {
        "index": index,
        "route_id": f"RouteScenario_{result.route_id}_rep0",
        "scenario_name": result.scenario,
        "status": status,
        "num_infractions": num,
        "infractions": infractions,
        "scores": {
            "score_route": round(result.completion, ROUND_DIGITS_SCORE),
            "score_penalty": round(infraction_penalty(result), ROUND_DIGITS_SCORE),
            "score_composed": route_score(result),
        },
        "meta": {
            "route_length": round(result.length_m, 3),
            "duration_game": round(result.duration_s, 3),
            "duration_system": 0.0,
        },
    }
