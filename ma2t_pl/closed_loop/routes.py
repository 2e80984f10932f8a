"""The closed loop's routes: which scenes of the world, how long, and which abilities they test.

A route is a scene of the synthetic world (``datamodules.synthetic.world.build_scene(seed, index,
samples)``, ``samples = 2 x duration_s``) and the stretch of the ego's lane that the world's own
expert drives in ``duration_s`` seconds from the scene's start
(:func:`~ma2t_pl.closed_loop.route_setup.build_route`). Its abilities are Bench2Drive's that it
tests: ``traffic_signs`` when it crosses a stop line (a traffic light or a stop sign),
``emergency_brake`` when the world's expert had to brake on it for a red-light runner, a
pedestrian, a crossing vehicle or a braking lead
(``datamodules.synthetic.scenarios.ABILITY_OF_TAG``). ``overtaking``, ``merging`` and ``give_way``
when the expert pulled out round an obstacle, out of a parking place or waited for oncoming traffic
at a left turn (``static_obstacle``, ``merge_gap``, ``oncoming_traffic``).

``DEFAULT_ROUTES`` are on world seed 1000, which no training split uses (the training data is
seed 0), picked by ``python scripts/closed_loop_routes.py`` (its docstring: the rule); a test
checks that every stored ability is what the world gives.
"""

from __future__ import annotations

from dataclasses import dataclass

from datamodules.spec import ABILITIES

ROUTE_SEED = 1000


@dataclass(frozen=True)
class RouteSpec:
    """One route's definition; ``route_id`` is an integer string, as Bench2Drive's tools read
    ``RouteScenario_<id>``."""

    route_id: str
    seed: int
    index: int
    duration_s: float
    abilities: tuple[str, ...]

    def __post_init__(self) -> None:
        unknown = set(self.abilities) - set(ABILITIES)
        if unknown:
            raise ValueError(f"route {self.route_id}: unknown abilities {sorted(unknown)}")
        if not self.route_id.isdigit():
            raise ValueError(f"route id {self.route_id!r} must be an integer string")
        if self.duration_s <= 0:
            raise ValueError(f"route {self.route_id}: duration_s must be positive")


def route_id(seed: int, index: int) -> str:
    return f"{seed}{index:04d}"


def _route(index: int, duration_s: float, *abilities: str, seed: int = ROUTE_SEED) -> RouteSpec:
    return RouteSpec(route_id(seed, index), seed, index, float(duration_s), tuple(abilities))


MG, OT, EB, GW, TS = ABILITIES  # merging, overtaking, emergency_brake, give_way, traffic_signs
SHORT_NAMES = {
    "merging": "MG",
    "overtaking": "OT",
    "emergency_brake": "EB",
    "give_way": "GW",
    "traffic_signs": "TS",
}

# fmt: off
DEFAULT_ROUTES: tuple[RouteSpec, ...] = (
    _route(0, 20, OT),  # 123 m; construction_zone, stop_sign_junction; expert bound by static_obstacle, stop_sign
    _route(1, 25, EB),  # 114 m; signalised_junction, stop_sign_junction; expert bound by crossing_vehicle, lead_braking, lead_vehicle
    _route(2, 30, EB, TS),  # 112 m; signalised_junction; expert bound by crossing_vehicle, lead_braking, lead_vehicle, red_light
    _route(5, 20, EB),  # 120 m; signalised_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle
    _route(12, 30, EB, TS),  # 192 m; signalised_junction, red_light_runner, lead_hard_brake; expert bound by lead_braking, lead_vehicle
    _route(16, 25, OT, EB),  # 155 m; broken_down_vehicle, signalised_junction; expert bound by green_light, pedestrian, static_obstacle, stop_sign
    _route(25, 20, OT),  # 54 m; construction_zone, unprotected_left_turn, signalised_junction; expert bound by green_light, lead_vehicle, static_obstacle
    _route(28, 35, OT),  # 129 m; broken_down_vehicle, signalised_junction, stop_sign_junction; expert bound by static_obstacle, stop_sign
    _route(30, 20, EB),  # 52 m; unprotected_left_turn, signalised_junction, red_light_runner; expert bound by crossing_vehicle, lead_braking, lead_vehicle
    _route(33, 35, EB),  # 68 m; unprotected_left_turn, signalised_junction, stop_sign_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by lead_braking, lead_vehicle, red_light, stop_sign
    _route(38, 35, EB, TS),  # 92 m; unprotected_left_turn, signalised_junction, stop_sign_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by crossing_vehicle, lead_braking, lead_vehicle
    _route(40, 20, MG),  # 57 m; parking_exit, lead_hard_brake; expert bound by lead_vehicle, merge_gap, stop_sign
    _route(42, 30, MG, EB, TS),  # 58 m; parking_exit, unprotected_left_turn, signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle, merge_gap, red_light
    _route(44, 40, OT, TS),  # 201 m; construction_zone, unprotected_left_turn, signalised_junction, stop_sign_junction; expert bound by static_obstacle, stop_sign
    _route(54, 40, OT, TS),  # 154 m; broken_down_vehicle, unprotected_left_turn, signalised_junction, red_light_runner; expert bound by green_light, red_light, static_obstacle, yellow_light
    _route(57, 30, TS),  # 127 m; unprotected_left_turn, signalised_junction, stop_sign_junction; expert bound by green_light, stop_sign
    _route(65, 20, EB),  # 102 m; unprotected_left_turn, signalised_junction; expert bound by lead_vehicle, pedestrian
    _route(71, 25, OT),  # 141 m; broken_down_vehicle; expert bound by static_obstacle
    _route(73, 35, TS),  # 30 m; unprotected_left_turn, signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by stop_sign, yellow_light
    _route(75, 20, EB, TS),  # 61 m; unprotected_left_turn, signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, lead_braking, lead_vehicle, pedestrian, red_light
    _route(78, 35, OT, TS),  # 126 m; broken_down_vehicle, signalised_junction; expert bound by green_light, red_light, static_obstacle, yellow_light
    _route(79, 40, OT, GW, TS),  # 215 m; broken_down_vehicle, unprotected_left_turn, signalised_junction; expert bound by green_light, lead_vehicle, oncoming_traffic, red_light, static_obstacle, yellow_light
    _route(89, 40, MG, EB, TS),  # 70 m; parking_exit, unprotected_left_turn, signalised_junction, stop_sign_junction; expert bound by green_light, lead_braking, lead_vehicle, merge_gap, pedestrian, red_light, stop_sign, yellow_light
    _route(91, 25, EB, TS),  # 113 m; signalised_junction, stop_sign_junction; expert bound by crossing_vehicle, lead_braking, lead_vehicle
    _route(92, 30, OT),  # 74 m; construction_zone, signalised_junction, stop_sign_junction; expert bound by red_light, static_obstacle
    _route(93, 35, OT, TS),  # 231 m; construction_zone, signalised_junction, stop_sign_junction; expert bound by green_light, lead_vehicle, red_light, static_obstacle, stop_sign
    _route(98, 35, EB, TS),  # 123 m; signalised_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle, pedestrian
    _route(103, 35, EB, TS),  # 89 m; signalised_junction, stop_sign_junction, red_light_runner, lead_hard_brake; expert bound by crossing_vehicle, lead_vehicle, pedestrian, red_light, stop_sign
    _route(107, 30, EB, TS),  # 100 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, lead_braking, lead_vehicle, red_light
    _route(110, 20, EB),  # 39 m; signalised_junction, stop_sign_junction; expert bound by lead_braking, lead_vehicle
    _route(113, 35, EB, GW, TS),  # 134 m; unprotected_left_turn, signalised_junction; expert bound by crossing_vehicle, green_light, oncoming_traffic, pedestrian, red_light, yellow_light
    _route(114, 40, OT, EB, TS),  # 166 m; broken_down_vehicle, unprotected_left_turn, signalised_junction; expert bound by green_light, pedestrian, red_light, static_obstacle
    _route(118, 35, OT),  # 113 m; broken_down_vehicle; expert bound by red_light, static_obstacle
    _route(119, 40, MG, EB),  # 23 m; parking_exit, unprotected_left_turn, signalised_junction, stop_sign_junction; expert bound by lead_braking, lead_vehicle, merge_gap, red_light
    _route(123, 35, EB, TS),  # 127 m; signalised_junction, stop_sign_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by lead_braking, lead_vehicle, pedestrian, stop_sign
    _route(125, 20, EB),  # 53 m; signalised_junction, stop_sign_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by lead_braking, lead_vehicle, pedestrian
    _route(126, 25, OT),  # 134 m; broken_down_vehicle, unprotected_left_turn, signalised_junction, stop_sign_junction; expert bound by static_obstacle, stop_sign
    _route(130, 20, EB, GW, TS),  # 30 m; unprotected_left_turn, signalised_junction; expert bound by crossing_vehicle, green_light, lead_braking, lead_vehicle, oncoming_traffic, pedestrian, red_light, yellow_light
    _route(134, 40, OT, TS),  # 204 m; construction_zone, signalised_junction, stop_sign_junction; expert bound by green_light, red_light, static_obstacle, stop_sign, yellow_light
    _route(135, 20, OT),  # 75 m; construction_zone, stop_sign_junction; expert bound by static_obstacle, stop_sign
    _route(173, 35, MG, EB),  # 23 m; parking_exit, unprotected_left_turn, signalised_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle, merge_gap, red_light
    _route(176, 25, EB, GW, TS),  # 108 m; unprotected_left_turn, signalised_junction, stop_sign_junction; expert bound by crossing_vehicle, green_light, oncoming_traffic, pedestrian, red_light
    _route(182, 30, EB, GW, TS),  # 30 m; unprotected_left_turn, signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, green_light, oncoming_traffic, red_light, stop_sign
    _route(185, 20, MG, EB),  # 49 m; parking_exit, unprotected_left_turn, signalised_junction, stop_sign_junction; expert bound by lead_braking, lead_vehicle, merge_gap, red_light
    _route(196, 25, EB, GW, TS),  # 63 m; unprotected_left_turn, signalised_junction, stop_sign_junction, red_light_runner, lead_hard_brake; expert bound by green_light, oncoming_traffic, red_light, red_light_runner, yellow_light
    _route(198, 35, GW, TS),  # 65 m; unprotected_left_turn, signalised_junction; expert bound by green_light, oncoming_traffic, red_light, yellow_light
    _route(201, 25, OT, EB, GW),  # 101 m; construction_zone, unprotected_left_turn, signalised_junction; expert bound by crossing_vehicle, green_light, oncoming_traffic, red_light, static_obstacle
    _route(211, 25, MG),  # 39 m; parking_exit, signalised_junction, lead_hard_brake; expert bound by lead_vehicle, merge_gap, red_light
    _route(329, 40, MG, EB, TS),  # 46 m; parking_exit, unprotected_left_turn, signalised_junction, stop_sign_junction; expert bound by crossing_vehicle, lead_braking, lead_vehicle, merge_gap, stop_sign
)
# 49 routes, 1450 s of expert driving, abilities {'overtaking': 17, 'emergency_brake': 30, 'traffic_signs': 27, 'merging': 8, 'give_way': 8}
# fmt: on

# two short routes for the tests and a first try of a policy (8 s: not a benchmark)
SMOKE_ROUTES: tuple[RouteSpec, ...] = (
    _route(26, 8, seed=1001),  # 88 m of free driving
    _route(75, 8, TS, seed=1001),  # 69 m, through a signalised junction 52 m after its start
)

ROUTE_SETS: dict[str, tuple[RouteSpec, ...]] = {"default": DEFAULT_ROUTES, "smoke": SMOKE_ROUTES}


def select_routes(names: list[str]) -> list[RouteSpec]:
    """Routes by set name (``default``, ``smoke``) or route id, in the order given, no repeats."""
    by_id = {r.route_id: r for routes in ROUTE_SETS.values() for r in routes}
    out: list[RouteSpec] = []
    for name in names:
        if name in ROUTE_SETS:
            chosen = list(ROUTE_SETS[name])
        elif name in by_id:
            chosen = [by_id[name]]
        else:
            known = ", ".join(ROUTE_SETS)
            raise ValueError(
                f"unknown route or route set {name!r}: give a set ({known}) or route ids "
                f"such as {next(iter(by_id), '10000000')}"
            )
        out += [r for r in chosen if r not in out]
    if not out:
        raise ValueError("no routes selected")
    return out
