"""``ma2t closed-loop``: drive routes of the synthetic world with checkpoints and reference
policies, score them as Bench2Drive does, write ``results.json``, ``table.md`` and animations.

``ma2t closed-loop --ckpt runs/vanilla_uniad_mini/checkpoints/last.ckpt --policy expert cv
--out closed_loop/`` runs every default route (``--routes``) with the model and the two reference
policies, ``--workers`` routes at a time, and writes one table row per policy;
``--attack clean uap:uap.pt`` makes a row per checkpoint and camera attack
(:mod:`~ma2t_pl.closed_loop.attacks`). The same command
writes the same ``results.json`` byte for byte (the wall times go to ``timing.json``); each
row's route results are also written to ``rows/NAME.json`` as soon as the row is done.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from datamodules.spec import CAMERA_NAMES, SYNTHETIC_VAL_SCENES
from ma2t_pl.cli_types import positive_int
from ma2t_pl.closed_loop.attacks import CameraAttackSpec, parse_attack
from ma2t_pl.closed_loop.routes import ROUTE_SEED, ROUTE_SETS, select_routes
from ma2t_pl.closed_loop.runner import (
    REFERENCE_POLICIES,
    PolicySpec,
    closed_loop_table,
    dumps,
    infraction_table,
    results_document,
    run_routes,
)
from ma2t_pl.closed_loop.scoring import results_to_json

BLIND_FILE = "blind_planner.pt"


def closed_loop_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ma2t closed-loop",
        description="Drive the synthetic world's routes with checkpoints and reference policies; "
        "Bench2Drive's scores in results.json and table.md.",
    )
    p.add_argument("--ckpt", type=Path, nargs="+", default=[], help="model checkpoint(s)")
    p.add_argument("--names", nargs="+", default=None, help="row names of the checkpoints")
    p.add_argument("--config", type=Path, default=None, help="YAML with model.model (and data)")
    p.add_argument("--model", default=None, help="uniad_mini | vad_mini (instead of --config)")
    p.add_argument(
        "--policy",
        nargs="+",
        default=[],
        choices=REFERENCE_POLICIES,
        help="reference rows: expert (the world's driver, true state), blind, cv",
    )
    p.add_argument(
        "--blind-planner",
        type=Path,
        default=None,
        help=f"a fitted blind planner ({BLIND_FILE} of an earlier run); default: fit it on the "
        "training split as ma2t baselines does",
    )
    p.add_argument(
        "--routes",
        nargs="+",
        default=["default"],
        help=f"route sets ({', '.join(ROUTE_SETS)}) or route ids (default: default)",
    )
    p.add_argument(
        "--attack",
        nargs="+",
        default=[],
        help="camera attacks on the checkpoints, a row each: clean, uap:FILE (ma2t attack uap), "
        "pgd_linf / pgd_l2 [:eps=EPS][:steps=K] (white box, per keyframe), "
        "corruption:NAME[:SEVERITY]; the reference rows are never attacked",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the attacks' random draws")
    p.add_argument("--workers", type=positive_int, default=2, help="routes run in parallel")
    p.add_argument("--gif", nargs="+", default=[], help="route id(s) to animate for every row")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--dataroot", default=None, help="training data of the blind planner")
    p.add_argument("--cache-dir", default=None, help="data cache of the blind planner's fit")
    p.add_argument(
        "--val-scenes",
        type=int,
        default=SYNTHETIC_VAL_SCENES,
        help="scenes held out of its fit (default: the data's val split, as the models' fit)",
    )
    return p


def _image_size(config: Path | None) -> tuple[int, int]:
    from datamodules.spec import DEFAULT_IMAGE_SIZE
    from ma2t_pl.evaluation.cli import read_config

    if config is None:
        return DEFAULT_IMAGE_SIZE
    size = (read_config(config).get("data") or {}).get("image_size")
    if size is None:
        return DEFAULT_IMAGE_SIZE
    if not (isinstance(size, list | tuple) and len(size) == 2):
        raise ValueError(f"{config}: data.image_size must be [width, height], got {size!r}")
    return (int(size[0]), int(size[1]))


def fit_blind(ns: argparse.Namespace, out: Path) -> Path:
    """Fit the blind planner on the training split (as ``ma2t baselines``, seed 0); its file."""
    from datamodules.datamodule import NuScenesDataModule
    from ma2t_pl.closed_loop.policies import fit_blind_planner, save_blind_planner

    dm = NuScenesDataModule(
        dataroot=ns.dataroot,
        cache_dir=ns.cache_dir,
        val_scenes=ns.val_scenes,
        num_workers=0,
        batch_size=32,
    )
    dm.prepare_data()
    dm.setup("fit")
    planner, steps = fit_blind_planner(dm.train_dataloader())
    path = out / BLIND_FILE
    save_blind_planner(planner, path, steps)
    print(f"fitted the blind planner ({steps} steps) into {path}")
    return path


def policy_specs(ns: argparse.Namespace, parser: argparse.ArgumentParser) -> list[PolicySpec]:
    from ma2t_pl.evaluation.cli import model_section
    from ma2t_pl.evaluation.runner import unique_names

    try:
        class_path, init_args = model_section(ns.config, ns.model)
        image_size = _image_size(ns.config)
    except (ValueError, FileNotFoundError) as err:
        parser.error(str(err))
    attacks = camera_attacks(ns, parser, image_size)  # before the blind planner's fit
    specs: list[PolicySpec] = []
    for kind in dict.fromkeys(ns.policy):  # in the order given, once each
        blind = None
        if kind == "blind":
            blind = str(ns.blind_planner) if ns.blind_planner else str(fit_blind(ns, ns.out))
        specs.append(PolicySpec(kind, kind, blind_path=blind))
    if ns.ckpt:
        names = ns.names or unique_names(ns.ckpt)
        if len(names) != len(ns.ckpt):
            parser.error(f"--names gives {len(names)} names for {len(ns.ckpt)} checkpoints")
        for name, ckpt in zip(names, ns.ckpt, strict=True):
            if not ckpt.is_file():
                parser.error(f"--ckpt {ckpt}: no such checkpoint file")
            for attack in attacks or [None]:
                row = name if attack is None else f"{name} {attack.label}"
                model = PolicySpec("model", row, str(ckpt), class_path, init_args)
                specs.append(replace(model, image_size=image_size, attack=attack))
    elif ns.names:
        parser.error("--names names checkpoints; give --ckpt")
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        parser.error(f"two rows share a name: {names}; give --names")
    return specs


def camera_attacks(
    ns: argparse.Namespace, parser: argparse.ArgumentParser, image_size: tuple[int, int]
) -> list[CameraAttackSpec]:
    """The ``--attack`` values, parsed and resolved for the cameras (a UAP file is read and its
    shape checked here, so a bad one fails before any route runs)."""
    shape = (len(CAMERA_NAMES), 3, image_size[1], image_size[0])
    out = []
    for text in dict.fromkeys(ns.attack):
        try:
            out.append(parse_attack(text, ns.seed).resolve(shape))
        except (ValueError, FileNotFoundError) as err:
            message = str(err)
            parser.error(message if message.startswith("--attack") else f"--attack {text}: {err}")
    return out


def file_stem(name: str) -> str:
    """A row name as a file name: runs of other characters than letters, digits, ``.``, ``-``
    and ``_`` become one ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "row"


def closed_loop_main(args: list[str]) -> dict[str, Any]:
    parser = closed_loop_parser()
    ns = parser.parse_args(args)
    if not ns.ckpt and not ns.policy:
        parser.error("give --ckpt CKPT and/or --policy expert|blind|cv")
    if ns.attack and not ns.ckpt:
        parser.error(
            "--attack applies to checkpoints (--ckpt); the reference rows (--policy) are never "
            "attacked"
        )
    if ns.blind_planner is not None and "blind" not in ns.policy:
        parser.error("--blind-planner is for --policy blind")
    if ns.blind_planner is not None and not ns.blind_planner.is_file():
        parser.error(f"--blind-planner {ns.blind_planner}: no such file")
    try:
        routes = select_routes(ns.routes)
    except ValueError as err:
        parser.error(str(err))
    ids = {r.route_id for r in routes}
    for route in ns.gif:
        if route not in ids:
            parser.error(f"--gif {route}: not one of the routes run (--routes)")
    ns.out.mkdir(parents=True, exist_ok=True)
    specs = policy_specs(ns, parser)
    for spec in specs:
        if spec.kind in ("model", "blind"):
            spec.build()  # fail here, with the file's name, not inside a worker
    rows, timing = {}, {}
    for spec in specs:
        start = time.perf_counter()
        rows[spec.name] = run_routes(routes, spec, ns.workers, progress=not ns.no_progress)
        timing[spec.name] = round(time.perf_counter() - start, 1)
        # each row's results as soon as they exist (scoring.results_from_json reads them)
        (ns.out / "rows").mkdir(exist_ok=True)
        (ns.out / "rows" / f"{file_stem(spec.name)}.json").write_text(
            results_to_json(rows[spec.name])
        )
    meta = {
        "route_seed": sorted({r.seed for r in routes}),
        "route_sets": ns.routes,
        "policies": {
            s.name: {
                "kind": s.kind,
                "checkpoint": s.checkpoint,
                "attack": s.attack.describe() if s.attack is not None else None,
            }
            for s in specs
        },
        "default_route_seed": ROUTE_SEED,
    }
    document = results_document(routes, rows, meta)
    (ns.out / "results.json").write_text(dumps(document))
    table = closed_loop_table(document) + "\n" + infraction_table(document)
    (ns.out / "table.md").write_text(table)
    (ns.out / "timing.json").write_text(
        json.dumps({"wall_s": timing, "workers": ns.workers, "routes": len(routes)}, indent=2)
        + "\n"
    )
    gifs = [write_animation(spec, route, ns.out) for spec in specs for route in ns.gif]
    print(table)
    for name, seconds in timing.items():
        print(f"{name}: {len(routes)} routes in {seconds} s with {ns.workers} worker(s)")
    written = ["results.json", "table.md", "timing.json", *(g.name for g in gifs)]
    print(f"wrote {', '.join(str(ns.out / w) for w in written)}")
    return document


def write_animation(spec: PolicySpec, route_id: str, out: Path) -> Path:
    """Run ``route_id`` again with ``spec``'s policy, recording, and write its GIF."""
    from ma2t_pl.closed_loop.animation import write_gif
    from ma2t_pl.closed_loop.route_setup import build_route
    from ma2t_pl.closed_loop.routes import select_routes as pick
    from ma2t_pl.closed_loop.simulator import ClosedLoop

    route = build_route(pick([route_id])[0])
    run = ClosedLoop(route, image_size=spec.image_size).run(spec.build(), record=True)
    title = f"{spec.name} on route {route_id}: RC {run.result.completion:.1f} %"
    return write_gif(route, run.keyframes, out / f"{file_stem(spec.name)}_{route_id}.gif", title)
