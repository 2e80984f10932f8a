"""Running policies over routes in parallel, and the results file and table they make.

``run_routes(specs, policy, workers)`` drives every route with one policy, in ``workers``
processes (spawned; each builds the policy once and runs single-threaded, so the results do not
depend on the number of workers), with a progress bar, and returns the
:class:`~ma2t_pl.closed_loop.scoring.RouteResult` s in route order. ``results_document`` and
``closed_loop_table`` turn the rows of several policies into ``results.json`` and the Markdown
table shaped like the paper's closed-loop table (Bench2Drive's driving score, success rate and
the five abilities' success rates).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from tqdm import tqdm

from datamodules.spec import ABILITIES, CAMERA_NAMES, DEFAULT_IMAGE_SIZE
from ma2t_pl.closed_loop.attacks import CameraAttackSpec
from ma2t_pl.closed_loop.policies import (
    BlindPolicy,
    ConstantVelocityPolicy,
    ExpertPolicy,
    ModelPolicy,
    Policy,
    load_blind_planner,
)
from ma2t_pl.closed_loop.routes import RouteSpec
from ma2t_pl.closed_loop.scoring import RouteResult, summary

REFERENCE_POLICIES = ("expert", "blind", "cv")
ABILITY_TITLES = {
    "merging": "Merging",
    "overtaking": "Overtaking",
    "emergency_brake": "Emergency Brake",
    "give_way": "Give Way",
    "traffic_signs": "Traffic Sign",
}


@dataclass(frozen=True)
class PolicySpec:
    """How a worker builds a policy: ``kind`` expert / cv / blind (``blind_path``) / model
    (``checkpoint`` with an optional ``class_path`` and ``init_args``, and an optional camera
    ``attack``)."""

    kind: str
    name: str
    checkpoint: str | None = None
    class_path: str | None = None
    init_args: dict[str, Any] = field(default_factory=dict)
    blind_path: str | None = None
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    attack: CameraAttackSpec | None = None

    @property
    def image_shape(self) -> tuple[int, int, int, int]:
        """One keyframe's camera images ``[N, 3, H, W]``."""
        return (len(CAMERA_NAMES), 3, self.image_size[1], self.image_size[0])

    def build(self) -> Policy:
        if self.attack is not None and self.kind != "model":
            raise ValueError(f"policy {self.name}: attacks apply to model policies only")
        if self.kind == "expert":
            return ExpertPolicy()
        if self.kind == "cv":
            return ConstantVelocityPolicy()
        if self.kind == "blind":
            if self.blind_path is None:
                raise ValueError("the blind policy needs a fitted planner (blind_path)")
            policy: Policy = BlindPolicy(load_blind_planner(Path(self.blind_path)))
        elif self.kind == "model":
            from ma2t_pl.evaluation.runner import load_model

            if self.checkpoint is None:
                raise ValueError("a model policy needs a checkpoint")
            model = load_model(Path(self.checkpoint), self.class_path, self.init_args)
            attack = self.attack.build(self.image_shape) if self.attack is not None else None
            policy = ModelPolicy(model, self.name, attack)
        else:
            raise ValueError(f"unknown policy kind {self.kind!r}")
        policy.name = self.name
        return policy


_WORKER: dict[str, Any] = {}


def _init_worker(spec: PolicySpec) -> None:
    """A pool process: one thread each, so the workers share the cores."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if spec.kind in ("blind", "model"):
        import torch

        torch.set_num_threads(1)
    _load_policy(spec)


def _load_policy(spec: PolicySpec) -> None:
    """The policy of this process; in the caller's own process its thread settings stay."""
    _WORKER["policy"] = spec.build()
    _WORKER["image_size"] = spec.image_size


@contextmanager
def _one_torch_thread(kind: str) -> Iterator[None]:
    """One torch thread while a model or the blind planner runs in the caller's process, as in
    a pool process (the same results whatever ``workers``), and the caller's count restored."""
    if kind not in ("blind", "model"):
        yield
        return
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _run_one(route: RouteSpec) -> RouteResult:
    from ma2t_pl.closed_loop.simulator import run_route

    return run_route(route, _WORKER["policy"], image_size=_WORKER["image_size"]).result


def run_routes(
    routes: Sequence[RouteSpec], policy: PolicySpec, workers: int = 1, progress: bool = True
) -> list[RouteResult]:
    """Every route driven by ``policy``, in route order; ``workers`` processes (1: in this one)."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    bar = tqdm(
        total=len(routes), desc=f"closed loop: {policy.name}", unit="route", disable=not progress
    )
    results: dict[str, RouteResult] = {}
    try:
        if workers == 1:
            _load_policy(policy)
            with _one_torch_thread(policy.kind):
                for route in routes:
                    results[route.route_id] = _run_one(route)
                    bar.update()
        else:
            with get_context("spawn").Pool(
                min(workers, len(routes)), initializer=_init_worker, initargs=(policy,)
            ) as pool:
                for result in pool.imap_unordered(_run_one, routes):
                    results[result.route_id] = result
                    bar.update()
    finally:
        bar.close()
        _WORKER.clear()
    return [results[r.route_id] for r in routes]


def row_summary(results: Sequence[RouteResult]) -> dict[str, Any]:
    return summary(results, total_routes=len(results))


def results_document(
    routes: Sequence[RouteSpec], rows: dict[str, list[RouteResult]], meta: dict[str, Any]
) -> dict[str, Any]:
    """``results.json``: the routes, and per row its summary and every route's result."""
    return {
        "meta": meta,
        "routes": [asdict(r) | {"abilities": list(r.abilities)} for r in routes],
        "rows": {
            name: {
                "summary": row_summary(results),
                "results": [r.to_dict() for r in results],
            }
            for name, results in rows.items()
        },
    }


def dumps(document: dict[str, Any]) -> str:
    """The document as stable JSON (sorted keys): the same runs give the same bytes."""
    return json.dumps(document, indent=2, sort_keys=True) + "\n"


def _pct(value: float | None) -> str:
    return "no routes" if value is None else f"{100 * value:.2f}"


def closed_loop_table(document: dict[str, Any]) -> str:
    """The paper's closed-loop table: driving score, success rate (%), and the abilities'
    success rates (%) with their mean, one row per policy."""
    titles = [ABILITY_TITLES[a] for a in ABILITIES]
    lines = [
        "| Method | Driving Score | Success Rate (%) | " + " | ".join(titles) + " | Mean |",
        "|---|---|---|" + "---|" * (len(titles) + 1),
    ]
    counts: dict[str, int] = dict.fromkeys(ABILITIES, 0)
    for route in document["routes"]:
        for a in route["abilities"]:
            counts[a] += 1
    for name, row in document["rows"].items():
        s = row["summary"]
        cells = [_pct(s["abilities"][a]) for a in ABILITIES] + [_pct(s["abilities"]["mean"])]
        lines.append(
            f"| {name} | {s['driving_score']:.2f} | {100 * s['success_rate']:.2f} | "
            + " | ".join(cells)
            + " |"
        )
    n = len(document["routes"])
    per = ", ".join(f"{ABILITY_TITLES[a]} {counts[a]}" for a in ABILITIES)
    lines += [
        "",
        f"{n} routes ({per}); driving score 0-100, rates in %; an ability's rate is over its "
        "routes, the mean over the abilities with routes (Bench2Drive's ability_benchmark.py).",
    ]
    policies = document.get("meta", {}).get("policies", {})
    if policies:
        lines += ["", "Rows:"]
        lines += [f"- {name}: {row_inputs(policies.get(name, {}))}" for name in document["rows"]]
    return "\n".join(lines) + "\n"


def row_inputs(policy: dict[str, Any]) -> str:
    """What a row's policy sees, for the table: its attack, or that it is a clean reference."""
    kind = policy.get("kind")
    if kind in REFERENCE_POLICIES:
        sees = "the true state" if kind == "expert" else "no cameras"
        return f"reference row, never attacked ({kind} sees {sees})"
    attack = policy.get("attack")
    return "the cameras as rendered (no attack)" if attack is None else attack["description"]


def infraction_table(document: dict[str, Any]) -> str:
    """Per row: route completion, infraction penalty and the infractions per km."""
    kinds = [
        ("collisions_pedestrian", "ped. coll."),
        ("collisions_vehicle", "veh. coll."),
        ("collisions_layout", "static coll."),
        ("red_light", "red light"),
        ("stop_infraction", "stop sign"),
        ("route_timeout", "timeout"),
        ("vehicle_blocked", "blocked"),
        ("route_dev", "deviation"),
    ]
    lines = [
        "| Method | Route Completion (%) | Infraction Penalty | km | "
        + " | ".join(f"{t} /km" for _, t in kinds)
        + " | off-route km |",
        "|---|---|---|---|" + "---|" * (len(kinds) + 1),
    ]
    for name, row in document["rows"].items():
        s = row["summary"]
        per_km = s["infractions_per_km"]
        lines.append(
            f"| {name} | {s['route_completion']:.2f} | {s['infraction_penalty']:.3f} | "
            f"{s['km_driven']:.2f} | "
            + " | ".join(f"{per_km[k]:.2f}" for k, _ in kinds)
            + f" | {per_km['outside_route_lanes']:.3f} |"
        )
    return "\n".join(lines) + "\n"
