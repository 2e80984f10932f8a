"""Pick the closed loop's default routes from the world's scenes and print them as Python.

The rule, so that the set is reproducible and blind to how any policy drives: scene ``index = 0, 1,
2, ...`` of world seed ``--seed`` (1000; the training data is seed 0) with duration
``DURATIONS[index % 5]`` (20, 25, 30, 35 or 40 s) becomes a route
(:func:`ma2t_pl.closed_loop.route_setup.build_route`) unless
:func:`~ma2t_pl.closed_loop.route_setup.check_route` refuses it (the world's expert drives less
than ``MIN_ROUTE_M``, stands at the route's end or starts too close to a stop line); routes are
taken in index order until there are ``--routes`` (40) of them with at least ``--per-ability`` (8)
for every one of Bench2Drive's five abilities; once the count is reached, only routes with a
missing ability are added. No policy is run: the expert's closed-loop score does not pick routes.

``python scripts/closed_loop_routes.py`` prints the ``DEFAULT_ROUTES`` entries of
``ma2t_pl/closed_loop/routes.py`` and a summary.
"""

from __future__ import annotations

import argparse
import multiprocessing
from collections import Counter

from datamodules.spec import ABILITIES
from ma2t_pl.closed_loop.route_setup import build_route
from ma2t_pl.closed_loop.routes import ROUTE_SEED, SHORT_NAMES, RouteSpec, route_id

DURATIONS = (20.0, 25.0, 30.0, 35.0, 40.0)


def candidate(seed_index: tuple[int, int]):
    """Scene ``index`` of world ``seed`` as a route, or why it makes none."""
    seed, index = seed_index
    duration = DURATIONS[index % len(DURATIONS)]
    spec = RouteSpec(route_id(seed, index), seed, index, duration, ())
    try:
        route = build_route(spec)
    except ValueError as err:
        return index, duration, None, str(err)
    summary = (route.abilities, route.length_m, route.setup.scenarios, route.expert_tags)
    return index, duration, summary, ""


def candidates(seed: int, workers: int, limit: int):
    """Every scene of ``seed`` in index order, built ``workers`` at a time."""
    with multiprocessing.Pool(workers) as pool:
        yield from pool.imap(candidate, ((seed, i) for i in range(limit)), chunksize=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=ROUTE_SEED)
    parser.add_argument("--routes", type=int, default=40)
    parser.add_argument("--per-ability", type=int, default=8)
    parser.add_argument("--max-index", type=int, default=400)
    parser.add_argument("--workers", type=int, default=2)
    ns = parser.parse_args()
    chosen, counts = [], Counter()
    for index, duration, route, why in candidates(ns.seed, ns.workers, ns.max_index):
        missing = [a for a in ABILITIES if counts[a] < ns.per_ability]
        if len(chosen) >= ns.routes and not missing:
            break
        if route is None:
            print(f"# skip {index}: {why}", flush=True)
            continue
        abilities = route[0]
        if len(chosen) >= ns.routes and not set(missing) & set(abilities):
            continue
        chosen.append((index, duration, route))
        counts.update(abilities)
    missing = [a for a in ABILITIES if counts[a] < ns.per_ability]
    if len(chosen) < ns.routes or missing:
        raise SystemExit(f"not enough routes below index {ns.max_index}: {dict(counts)}")
    print("DEFAULT_ROUTES: tuple[RouteSpec, ...] = (")
    for index, duration, (abilities, length, scenarios, tags) in chosen:
        args = ", ".join([str(index), f"{duration:g}", *(SHORT_NAMES[a] for a in abilities)])
        print(
            f"    _route({args}),  # {length:.0f} m; "
            f"{', '.join(scenarios) or 'no scenario'}; "
            f"expert bound by {', '.join(tags) or 'nothing'}"
        )
    print(")")
    total = sum(d for _, d, _ in chosen)
    print(f"# {len(chosen)} routes, {total:g} s of expert driving, abilities {dict(counts)}")


if __name__ == "__main__":
    main()
