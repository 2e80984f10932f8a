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
    _route(3, 35, MG, EB),  # 38 m; parking_exit, unprotected_left_turn, signalised_junction; expert bound by lead_braking, lead_vehicle, merge_gap, red_light
    _route(5, 20),  # 174 m; signalised_junction; expert bound by lead_vehicle
    _route(7, 30, TS),  # 131 m; signalised_junction, stop_sign_junction, red_light_runner, lead_hard_brake; expert bound by green_light, lead_vehicle, red_light, stop_sign, yellow_light
    _route(8, 35, EB, TS),  # 69 m; unprotected_left_turn, signalised_junction; expert bound by green_light, lead_braking, lead_vehicle, red_light, yellow_light
    _route(9, 40, EB, GW, TS),  # 101 m; unprotected_left_turn, signalised_junction, stop_sign_junction, red_light_runner, pedestrian_behind_parked; expert bound by green_light, lead_braking, lead_vehicle, oncoming_traffic, pedestrian, red_light, stop_sign, yellow_light
    _route(10, 20, EB, TS),  # 25 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, green_light, lead_braking, lead_vehicle, red_light, yellow_light
    _route(12, 30, EB, TS),  # 133 m; signalised_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by lead_braking, lead_vehicle
    _route(18, 35, MG, EB, TS),  # 74 m; parking_exit, unprotected_left_turn, signalised_junction, stop_sign_junction; expert bound by green_light, lead_braking, lead_vehicle, merge_gap, pedestrian, red_light, stop_sign, yellow_light
    _route(21, 25, EB, TS),  # 45 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, lead_braking, lead_vehicle, red_light, stop_sign
    _route(22, 30, EB, TS),  # 136 m; signalised_junction, stop_sign_junction; expert bound by crossing_vehicle, green_light, pedestrian, red_light, stop_sign
    _route(25, 20, OT),  # 77 m; construction_zone, unprotected_left_turn, signalised_junction; expert bound by red_light, static_obstacle
    _route(30, 20, EB),  # 61 m; unprotected_left_turn, signalised_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by crossing_vehicle, lead_braking, lead_vehicle, pedestrian
    _route(31, 25, OT, TS),  # 128 m; construction_zone, signalised_junction, red_light_runner; expert bound by green_light, red_light, static_obstacle
    _route(33, 35, EB, TS),  # 107 m; unprotected_left_turn, signalised_junction, stop_sign_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by lead_braking, lead_vehicle, red_light, stop_sign, yellow_light
    _route(35, 20, EB, TS),  # 37 m; signalised_junction, stop_sign_junction, pedestrian_behind_parked; expert bound by crossing_vehicle, lead_vehicle, yellow_light
    _route(39, 40, EB, GW, TS),  # 68 m; unprotected_left_turn, signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by green_light, oncoming_traffic, pedestrian, red_light, stop_sign, yellow_light
    _route(40, 20, MG, EB),  # 65 m; parking_exit; expert bound by crossing_vehicle, lead_vehicle, merge_gap, stop_sign
    _route(41, 25, EB, TS),  # 123 m; unprotected_left_turn, signalised_junction, stop_sign_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by green_light, lead_braking, lead_vehicle, red_light
    _route(52, 30, EB, TS),  # 72 m; unprotected_left_turn, signalised_junction, stop_sign_junction, red_light_runner, lead_hard_brake; expert bound by green_light, lead_braking, lead_vehicle, red_light, red_light_runner, yellow_light
    _route(54, 40, OT, EB, TS),  # 190 m; construction_zone, unprotected_left_turn, signalised_junction; expert bound by green_light, pedestrian, red_light, static_obstacle, yellow_light
    _route(56, 25, EB, TS),  # 78 m; unprotected_left_turn, signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, lead_braking, lead_vehicle, red_light
    _route(58, 35, EB, TS),  # 146 m; unprotected_left_turn, signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle, stop_sign
    _route(61, 25, EB, TS),  # 50 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle, pedestrian, stop_sign
    _route(62, 30, TS),  # 98 m; signalised_junction; expert bound by green_light, red_light, yellow_light
    _route(64, 40, EB, TS),  # 119 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle, red_light, stop_sign, yellow_light
    _route(70, 20, EB),  # 75 m; signalised_junction, stop_sign_junction; expert bound by lead_braking, lead_vehicle, pedestrian
    _route(71, 25, OT),  # 131 m; construction_zone; expert bound by static_obstacle
    _route(72, 30, EB, GW, TS),  # 79 m; unprotected_left_turn, signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, green_light, lead_braking, lead_vehicle, oncoming_traffic, red_light, stop_sign, yellow_light
    _route(75, 20, EB),  # 49 m; unprotected_left_turn, signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle
    _route(78, 35, OT, EB),  # 36 m; construction_zone, signalised_junction; expert bound by crossing_vehicle, red_light, static_obstacle
    _route(80, 20, EB, GW, TS),  # 39 m; unprotected_left_turn, signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle, oncoming_traffic, pedestrian, red_light
    _route(82, 30, EB, TS),  # 58 m; unprotected_left_turn, signalised_junction, stop_sign_junction, red_light_runner, lead_hard_brake; expert bound by green_light, lead_braking, lead_vehicle, red_light, red_light_runner, stop_sign, yellow_light
    _route(83, 35, GW, TS),  # 97 m; unprotected_left_turn, signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by green_light, lead_vehicle, oncoming_traffic, red_light, yellow_light
    _route(84, 40, OT, EB, TS),  # 143 m; broken_down_vehicle, unprotected_left_turn, signalised_junction, stop_sign_junction; expert bound by crossing_vehicle, green_light, lead_vehicle, pedestrian, red_light, static_obstacle, stop_sign
    _route(85, 20, EB),  # 72 m; unprotected_left_turn, signalised_junction, stop_sign_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by lead_braking, lead_vehicle
    _route(91, 25, EB),  # 104 m; signalised_junction, stop_sign_junction, red_light_runner, lead_hard_brake; expert bound by lead_braking, lead_vehicle
    _route(93, 35, OT, TS),  # 250 m; construction_zone, signalised_junction, stop_sign_junction; expert bound by green_light, red_light, static_obstacle, stop_sign
    _route(98, 35, EB, TS),  # 110 m; signalised_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle
    _route(103, 35, EB, TS),  # 97 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, lead_braking, lead_vehicle, red_light, stop_sign
    _route(114, 40, OT, EB, GW, TS),  # 191 m; broken_down_vehicle, unprotected_left_turn, signalised_junction; expert bound by green_light, oncoming_traffic, pedestrian, red_light, static_obstacle
    _route(119, 40, MG, EB, TS),  # 40 m; parking_exit, unprotected_left_turn, signalised_junction, stop_sign_junction; expert bound by crossing_vehicle, lead_braking, lead_vehicle, merge_gap, red_light
    _route(142, 30, EB, GW, TS),  # 172 m; unprotected_left_turn, signalised_junction, pedestrian_behind_parked; expert bound by green_light, oncoming_traffic, pedestrian, red_light
    _route(145, 20, EB, GW, TS),  # 55 m; unprotected_left_turn, signalised_junction, stop_sign_junction, red_light_runner; expert bound by crossing_vehicle, green_light, lead_vehicle, oncoming_traffic, pedestrian, red_light, yellow_light
    _route(183, 35, MG, EB),  # 29 m; parking_exit, unprotected_left_turn, signalised_junction; expert bound by lead_braking, lead_vehicle, merge_gap, yellow_light
    _route(204, 40, MG, EB, TS),  # 52 m; parking_exit, unprotected_left_turn, signalised_junction, red_light_runner; expert bound by lead_braking, lead_vehicle, merge_gap, red_light
    _route(211, 25, MG, EB),  # 84 m; parking_exit, signalised_junction; expert bound by lead_braking, lead_vehicle, merge_gap, red_light
    _route(214, 40, MG, EB),  # 30 m; parking_exit, signalised_junction, stop_sign_junction; expert bound by lead_braking, lead_vehicle, merge_gap, yellow_light
)
# 48 routes, 1425 s of expert driving, abilities {'overtaking': 9, 'merging': 8, 'emergency_brake': 39, 'traffic_signs': 33, 'give_way': 8}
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
