"""The closed loop's routes: which scenes of the world, how long, and which abilities they test.

A route is a scene of the synthetic world (``datamodules.world.build_scene(seed, index,
samples)``, ``samples = 2 x duration_s``) and the stretch of the ego's lane that the world's own
expert drives in ``duration_s`` seconds from the scene's start
(:func:`~ma2t_pl.closed_loop.simulator.build_route`). Its abilities are Bench2Drive's that it
tests: ``traffic_signs`` when it crosses a stop line (a traffic light or a stop sign),
``emergency_brake`` when the world's expert had to brake on it for a red-light runner, a
pedestrian, a crossing vehicle or a braking lead (``datamodules.scenarios.ABILITY_OF_TAG``).
The world has no merging, overtaking or give-way scenario yet (docs/scenarios.md), so no route
tests those three: their columns read "no routes".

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
    _route(3, 35, TS),  # 341 m; signalised_junction; expert bound by green_light, red_light, yellow_light
    _route(6, 25, TS),  # 89 m; signalised_junction, stop_sign_junction; expert bound by green_light, red_light, stop_sign
    _route(7, 30, TS),  # 94 m; signalised_junction, stop_sign_junction; expert bound by green_light, red_light, stop_sign, yellow_light
    _route(8, 35, EB, TS),  # 88 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by green_light, lead_braking, lead_vehicle, red_light
    _route(10, 20, EB, TS),  # 45 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle
    _route(11, 25, EB, TS),  # 83 m; signalised_junction, stop_sign_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by crossing_vehicle, green_light, lead_braking, lead_vehicle, pedestrian, red_light, yellow_light
    _route(12, 30, EB, TS),  # 87 m; signalised_junction; expert bound by green_light, lead_vehicle, pedestrian, red_light, yellow_light
    _route(17, 30, EB, TS),  # 119 m; signalised_junction, stop_sign_junction; expert bound by green_light, pedestrian, red_light, stop_sign
    _route(22, 30, EB, TS),  # 139 m; signalised_junction, stop_sign_junction; expert bound by crossing_vehicle, green_light, lead_braking, lead_vehicle, red_light, stop_sign
    _route(25, 20, EB),  # 41 m; signalised_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle
    _route(27, 30, EB, TS),  # 194 m; signalised_junction, red_light_runner; expert bound by lead_braking, lead_vehicle
    _route(29, 40, EB, TS),  # 181 m; signalised_junction, stop_sign_junction; expert bound by green_light, pedestrian, red_light, yellow_light
    _route(31, 25, TS),  # 231 m; signalised_junction; expert bound by green_light, red_light
    _route(32, 30, EB, TS),  # 54 m; signalised_junction, lead_hard_brake; expert bound by crossing_vehicle, green_light, lead_braking, lead_vehicle, red_light, yellow_light
    _route(34, 40, TS),  # 188 m; signalised_junction, stop_sign_junction; expert bound by green_light, red_light, stop_sign, yellow_light
    _route(35, 20, EB, TS),  # 46 m; signalised_junction, red_light_runner, lead_hard_brake; expert bound by green_light, lead_vehicle, pedestrian, red_light, red_light_runner
    _route(38, 35, EB, TS),  # 255 m; signalised_junction, stop_sign_junction; expert bound by crossing_vehicle, green_light, lead_vehicle, pedestrian, red_light
    _route(40, 20, EB),  # 102 m; signalised_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by crossing_vehicle, green_light, lead_braking, lead_vehicle, pedestrian
    _route(47, 30, EB),  # 116 m; signalised_junction, lead_hard_brake; expert bound by crossing_vehicle, lead_braking, lead_vehicle
    _route(49, 40, EB, TS),  # 244 m; signalised_junction, red_light_runner, pedestrian_behind_parked, lead_hard_brake; expert bound by green_light, lead_braking, lead_vehicle, red_light
    _route(50, 20, EB, TS),  # 26 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, lead_braking, lead_vehicle, red_light, stop_sign
    _route(52, 30, EB, TS),  # 62 m; signalised_junction, stop_sign_junction, red_light_runner, pedestrian_behind_parked, lead_hard_brake; expert bound by lead_vehicle, pedestrian, stop_sign
    _route(54, 40, EB, TS),  # 108 m; signalised_junction, red_light_runner, lead_hard_brake; expert bound by crossing_vehicle, green_light, lead_braking, lead_vehicle, red_light, yellow_light
    _route(55, 20, EB, TS),  # 82 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, lead_braking, lead_vehicle
    _route(68, 35, TS),  # 181 m; signalised_junction; expert bound by green_light, red_light
    _route(71, 25, EB),  # 121 m; signalised_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle, pedestrian
    _route(72, 30, EB, TS),  # 98 m; signalised_junction, stop_sign_junction, pedestrian_behind_parked; expert bound by green_light, pedestrian, red_light, stop_sign, yellow_light
    _route(81, 25, EB),  # 82 m; signalised_junction, red_light_runner, pedestrian_behind_parked, lead_hard_brake; expert bound by lead_braking, lead_vehicle, pedestrian
    _route(82, 30, EB, TS),  # 69 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle
    _route(85, 20, EB),  # 99 m; pedestrian_behind_parked; expert bound by pedestrian, stop_sign
    _route(86, 25, TS),  # 101 m; signalised_junction, stop_sign_junction; expert bound by green_light, red_light, yellow_light
    _route(91, 25, EB),  # 117 m; stop_sign_junction, lead_hard_brake; expert bound by lead_braking, lead_vehicle
    _route(92, 30, EB, TS),  # 99 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by lead_vehicle, pedestrian
    _route(96, 25, EB, TS),  # 107 m; signalised_junction, red_light_runner, pedestrian_behind_parked; expert bound by lead_vehicle, pedestrian, red_light
    _route(103, 35, EB, TS),  # 112 m; signalised_junction, stop_sign_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by pedestrian, red_light, stop_sign, yellow_light
    _route(105, 20, EB, TS),  # 60 m; signalised_junction, stop_sign_junction; expert bound by crossing_vehicle, green_light, lead_vehicle, pedestrian, red_light, stop_sign
    _route(108, 35, EB, TS),  # 98 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, lead_braking, lead_vehicle, red_light, stop_sign
    _route(109, 40, EB, TS),  # 108 m; signalised_junction, stop_sign_junction, pedestrian_behind_parked, lead_hard_brake; expert bound by green_light, lead_braking, lead_vehicle, red_light, stop_sign, yellow_light
    _route(113, 35, EB, TS),  # 126 m; signalised_junction, stop_sign_junction, lead_hard_brake; expert bound by crossing_vehicle, green_light, lead_vehicle, red_light, stop_sign
    _route(114, 40, EB, TS),  # 298 m; signalised_junction; expert bound by crossing_vehicle, lead_braking, lead_vehicle, red_light
)
# 40 routes, 1175 s of expert driving, abilities {'traffic_signs': 33, 'emergency_brake': 33}
# fmt: on

# two short routes for the tests and a first try of a policy (8 s: not a benchmark)
SMOKE_ROUTES: tuple[RouteSpec, ...] = (
    _route(26, 8, seed=1001),  # 87 m of free driving
    _route(45, 8, TS, seed=1001),  # 54 m, through a signalised junction 35 m after its start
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
