"""``ma2t experiment``: run one of the paper's experiments end to end, resumably.

``ma2t experiment main-table --preset small --out experiments/small`` trains what the table
needs, evaluates it and writes ``experiments/small/main-table/tables.md`` (and ``.json``, and
a ``report/`` folder with the figures). Run it again and finished steps are skipped; an
interrupted training continues from its last checkpoint. Several experiments (or ``all``) share
one output folder and reuse each other's runs. ``--dry-run`` lists the steps and whether each
is done; ``--report-only`` writes the tables of what is finished so far. ``--devices``/``--num-nodes`` go to every Trainer, so under ``srun`` the same command
trains with DDP.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Any

from lightning.fabric.utilities.rank_zero import rank_zero_only

from ma2t_pl.experiments.catalogue import EXPERIMENTS, get_experiment, workspace_root
from ma2t_pl.experiments.jobs import EvalJob, TrainJob, TransferJob
from ma2t_pl.experiments.presets import PRESETS, Preset, get_preset
from ma2t_pl.experiments.scheduler import run_jobs, unique_jobs
from ma2t_pl.experiments.workspace import Workspace
from ma2t_pl.models.registry import MODELS


def experiment_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ma2t experiment",
        description="Train, evaluate and tabulate one of the paper's experiments (resumable).",
    )
    p.add_argument("names", nargs="*", help=f"experiments: {', '.join(EXPERIMENTS)} or all")
    p.add_argument("--preset", default="small", help=f"one of {', '.join(PRESETS)}")
    p.add_argument(
        "--models",
        help="comma-separated models the tables are of, instead of the preset's "
        f"(of {', '.join(MODELS)}), e.g. vad_mini for VAD-mini's main table",
    )
    p.add_argument("--out", type=Path, default=None, help="output folder (experiments/<preset>)")
    p.add_argument("--accelerator", default="auto")
    p.add_argument("--devices", default="1", help="devices per node for every run")
    p.add_argument("--num-nodes", type=int, default=1)
    p.add_argument("--dry-run", action="store_true", help="list the steps, run nothing")
    p.add_argument(
        "--report-only", action="store_true", help="tables of the finished steps, run nothing"
    )
    p.add_argument("--list", action="store_true", help="list the experiments and presets")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def experiment_main(args: list[str]) -> dict[str, Any]:
    parser = experiment_parser()
    ns = parser.parse_args(args)
    if ns.list:
        print("experiments: " + ", ".join(EXPERIMENTS) + "\npresets: " + ", ".join(PRESETS))
        return {}
    if not ns.names:
        parser.error("name at least one experiment (or all); --list shows them")
    names = list(EXPERIMENTS) if ns.names == ["all"] else ns.names
    try:
        preset = get_preset(ns.preset)
        if ns.models:
            preset = with_models(preset, ns.models)
        experiments = [get_experiment(n, preset) for n in names]
    except ValueError as err:
        parser.error(str(err))
    devices: int | str = int(ns.devices) if ns.devices.isdigit() else ns.devices
    ws = Workspace(
        workspace_root(ns.out, preset), preset, ns.accelerator, devices, ns.num_nodes,
        progress=not ns.no_progress,
    )  # fmt: skip
    if ns.dry_run:
        for exp in experiments:
            print(f"{exp.name}:")
            for name, job in unique_jobs(exp.jobs).items():
                state = "done" if job.done_file(ws).exists() else "to run"
                print(f"  {type(job).__name__:<12} {name:<48} {state}")
        return {}
    from ma2t_pl.experiments.tables import write_experiment_report

    written = {}
    for exp in experiments:
        run = finished_records if ns.report_only else run_jobs
        records = run(exp.jobs, ws)
        if rank_zero_only.rank != 0:  # the other ranks write nothing
            continue
        path = write_experiment_report(exp, ws, records)
        figures = write_figures(exp.jobs, ws, path.parent / "report")
        print(path.read_text())
        print(f"wrote {path}" + "".join(f", {f}" for f in figures))
        written[exp.name] = path
    return written


def with_models(preset: Preset, models: str) -> Preset:
    """The preset with its tables over ``models`` (runs stay in the same output folder)."""
    names = tuple(m.strip() for m in models.split(",") if m.strip())
    unknown = [m for m in names if m not in MODELS]
    if unknown or not names:
        raise ValueError(f"--models must name models of {', '.join(MODELS)}, got {models!r}")
    return replace(preset, models=names)


def finished_records(jobs: list[Any], ws: Workspace) -> dict[str, dict[str, Any]]:
    """The records of the jobs that are done (missing cells of the others print as ``-``)."""
    import json

    return {
        name: json.loads(job.done_file(ws).read_text())
        for name, job in unique_jobs(jobs).items()
        if job.done_file(ws).exists()
    }


def write_figures(jobs: list[Any], ws: Workspace, out: Path) -> list[Path]:
    """The report's tables and figures over the experiment's results (DWAA from its runs)."""
    from ma2t_pl.evaluation.report import write_report

    unique = unique_jobs(jobs).values()
    results = [
        j.done_file(ws)
        for j in unique
        if isinstance(j, EvalJob | TransferJob) and j.done_file(ws).exists()
    ]
    runs = [
        ws.runs / j.name
        for j in unique
        if isinstance(j, TrainJob) and j.method == "ma2t" and j.done_file(ws).exists()
    ]
    if not results:
        return []
    out.mkdir(parents=True, exist_ok=True)
    return write_report(results, out, runs)
