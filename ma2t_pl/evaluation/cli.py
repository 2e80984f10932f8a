"""``ma2t evaluate`` and ``ma2t report``: argument parsing around the runner and the report.

``ma2t evaluate --ckpt A.ckpt B.ckpt --config configs/ma2t_uniad_mini.yaml --attacks clean,fgsm
--out eval/`` writes ``eval/results.json``, ``eval/table.md`` and ``eval/table.csv``;
``ma2t report --results eval/results.json [--runs runs/ma2t_uniad_mini/version_0 ...]`` redraws
the tables and the PNG figures. Both return what they computed, for use from Python.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import yaml
from lightning.fabric.utilities.rank_zero import rank_zero_only

from ma2t_pl.adversary.schedules import STEP_RULES
from ma2t_pl.checkpoints import class_path
from ma2t_pl.cli_types import positive_int
from ma2t_pl.evaluation.naming import unique_names
from ma2t_pl.evaluation.objectives import OBJECTIVES
from ma2t_pl.evaluation.report import write_report, write_tables
from ma2t_pl.evaluation.runner import evaluate
from ma2t_pl.evaluation.specs import AttackSettings, parse_attacks
from ma2t_pl.evaluation.trainer import EvaluationRun
from ma2t_pl.models.registry import model_class

DEFAULT_ATTACKS = "clean,fgsm,mifgsm,pgd_linf,pgd_l2,pgd_l1,autoattack"
DATA_OPTIONS = (
    "dataroot",
    "version",
    "val_scenes",
    "val_stride",
    "batch_size",
    "num_workers",
    "cache_dir",
)
INT_OPTIONS = ("val_scenes", "val_stride", "batch_size", "num_workers")


def evaluate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ma2t evaluate",
        description="Clean and attacked evaluation of checkpoints: results.json, table.md/csv.",
    )
    p.add_argument("--ckpt", type=Path, nargs="+", required=True, help="checkpoint(s) to judge")
    p.add_argument("--names", nargs="+", default=None, help="row names (default: run folders)")
    p.add_argument("--config", type=Path, default=None, help="YAML with model.model and data")
    p.add_argument("--model", default=None, help="uniad_mini | vad_mini (instead of --config)")
    p.add_argument(
        "--attacks",
        default=DEFAULT_ATTACKS,
        help="comma list; 'clean' included; also the input conditions camera_shuffle, grey",
    )
    p.add_argument("--adaptive", default="", help="module_wise,sub_loss,plan_targeted")
    p.add_argument("--corruptions", default="", help="e.g. contrast:1-5,snow:3")
    p.add_argument("--objective", default="total", choices=OBJECTIVES)
    p.add_argument(
        "--protocol",
        default="madry",
        choices=STEP_RULES,
        help="PGD step rule: madry (2.5 eps/K, K=10, the default) or paper (eps/K, K=5)",
    )
    p.add_argument("--steps", type=positive_int, default=None, help="PGD steps K (protocol's)")
    p.add_argument("--apgd-steps", type=positive_int, default=None, help="APGD iterations (100)")
    p.add_argument("--restarts", type=positive_int, default=None, help="restarts (5, APGD 1)")
    p.add_argument("--square-queries", type=positive_int, default=None, help="Square query budget")
    p.add_argument("--limit-batches", type=positive_int, default=None, help="val batches to use")
    p.add_argument("--transfer-from", type=Path, nargs="+", default=None, help="source ckpt(s)")
    p.add_argument(
        "--sanity",
        action="store_true",
        help="run the attack sanity checks and a reference PGD; exit 1 if the PGD beats them",
    )
    p.add_argument("--figure", action="store_true", help="draw sample.png: clean/attacked/defended")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--accelerator", default="auto")
    p.add_argument("--devices", default="1")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    for option in DATA_OPTIONS:
        p.add_argument(f"--{option.replace('_', '-')}", default=None, help=f"data.{option}")
    return p


def model_section(config: Path | None, model: str | None) -> tuple[str | None, dict[str, Any]]:
    """(class path, init args) from ``--config``'s ``model.model`` or ``--model``; else none."""
    if config is not None and model is not None:
        raise ValueError("give --config or --model, not both")
    if model is not None:
        return class_path(model_class(model, "--model")), {}
    if config is None:
        return None, {}
    section = read_config(config).get("model", {}).get("model")
    if not isinstance(section, dict) or "class_path" not in section:
        raise ValueError(f"{config}: needs a model.model section with a class_path")
    return str(section["class_path"]), dict(section.get("init_args") or {})


def read_config(config: Path) -> dict[str, Any]:
    if not config.is_file():
        raise FileNotFoundError(f"config {config} does not exist")
    data = yaml.safe_load(config.read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{config}: expected a YAML mapping at the top level")
    return data


def data_settings(ns: argparse.Namespace) -> dict[str, Any]:
    """The datamodule arguments: the config's ``data`` section, then the command-line options."""
    data = dict(read_config(ns.config).get("data") or {}) if ns.config else {}
    for option in DATA_OPTIONS:
        value = getattr(ns, option)
        if value is not None:
            data[option] = int(value) if option in INT_OPTIONS else value
    return data


def evaluate_main(args: list[str]) -> dict[str, Any]:
    parser = evaluate_parser()
    ns = parser.parse_args(args)
    from datamodules.datamodule import NuScenesDataModule

    try:
        specs = parse_attacks(ns.attacks, ns.adaptive, ns.corruptions)
        class_path, init_args = model_section(ns.config, ns.model)
    except ValueError as err:
        parser.error(str(err))
    names = ns.names or unique_names(ns.ckpt)
    if len(names) != len(ns.ckpt):
        parser.error(f"--names gives {len(names)} names for {len(ns.ckpt)} checkpoints")
    sources = None
    if ns.transfer_from:
        sources = dict(zip(unique_names(ns.transfer_from), ns.transfer_from, strict=True))
    ns.out.mkdir(parents=True, exist_ok=True)
    devices: int | str = int(ns.devices) if ns.devices.isdigit() else ns.devices
    run = EvaluationRun(
        limit_batches=ns.limit_batches if ns.limit_batches is not None else 1.0,
        accelerator=ns.accelerator,
        devices=devices,
        progress=not ns.no_progress,
    )
    settings = AttackSettings(
        ns.steps, ns.restarts, ns.square_queries, ns.objective, ns.seed, ns.protocol, ns.apgd_steps
    )
    results = evaluate(
        dict(zip(names, ns.ckpt, strict=True)),
        NuScenesDataModule(**data_settings(ns)),
        specs,
        settings,
        run,
        class_path=class_path,
        init_args=init_args,
        transfer_from=sources,
        sanity=ns.sanity,
        work_dir=ns.out,
        figure=ns.out / "sample.png" if ns.figure else None,
    )
    if rank_zero_only.rank == 0:  # under DDP every rank holds the same results
        (ns.out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
        written = write_tables(results, ns.out)
        print(f"wrote {ns.out / 'results.json'}, " + ", ".join(str(p) for p in written))
    beaten = [c for c in results.get("sanity") or [] if reference_failed(c)]
    if beaten:
        for check in beaten:
            print(f"ma2t evaluate: SANITY CHECK FAILED: {check['detail']}", file=sys.stderr)
        print(
            "ma2t evaluate: the evaluation is weaker than a plain PGD, so its numbers overstate "
            "robustness (results written; raise --steps/--restarts or use --protocol madry)",
            file=sys.stderr,
        )
        raise SystemExit(1)
    return results


def reference_failed(check: dict[str, Any]) -> bool:
    """A failed ``reference_pgd`` sanity check (:func:`ma2t_pl.evaluation.sanity.reference_check`)."""
    return check["name"].startswith("reference_pgd") and not check["passed"]


def report_main(args: list[str]) -> list[Path]:
    parser = argparse.ArgumentParser(
        prog="ma2t report",
        description="Tables (Markdown, CSV) and PNG figures from results.json and training logs.",
    )
    parser.add_argument("--results", type=Path, nargs="+", required=True, help="results.json")
    parser.add_argument("--out", type=Path, default=None, help="folder (default: the first's)")
    parser.add_argument(
        "--runs", type=Path, nargs="*", default=(), help="TensorBoard run folders (DWAA, losses)"
    )
    ns = parser.parse_args(args)
    out = ns.out or ns.results[0].parent
    written = write_report(ns.results, out, list(ns.runs))
    print("wrote " + ", ".join(str(p) for p in written))
    return written
