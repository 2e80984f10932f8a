"""An experiment (its jobs and the tables it reports) and the job builders every experiment shares.

Job names encode what they are (``ma2t_uniad_mini_s0_without-img``), so two experiments that
need the same run share it: the ablations reuse the main table's vanilla and MA2T runs. Every
evaluation of a trained model uses the paper's attack (``PAPER_ATTACK``) unless the experiment
is about attacks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ma2t_pl.config_files import load_config
from ma2t_pl.experiments.jobs import EvalJob, Job, TrainJob
from ma2t_pl.experiments.presets import Preset

PAPER_ATTACK = "clean,pgd_linf"
BASELINES: tuple[tuple[str, str], ...] = (
    ("vanilla", "Vanilla"),
    ("vanilla_ft", "Vanilla-FT"),
    ("fat", "F-AT"),
    ("p1", "P1"),
    ("p2", "P2"),
    ("pinf", "Pinf"),
    ("ma2t", "MA2T"),
)


@dataclass
class Experiment:
    """The jobs of one experiment and the tables it reports."""

    name: str
    jobs: list[Job]
    tables: list[TableSpec]


@dataclass
class TableSpec:
    """A table: ``rows`` x ``columns``; each cell reads ``metric`` of an attack in a results file.

    ``cells[(row, column)] = (eval job, checkpoint label, attack label)``; cells of several seeds
    are listed under the same key and reported as mean and spread. ``reference_row`` (compare
    each cell with that row's cell in its column) or ``reference_column`` (with that column's
    cell in its row) adds a table of paired per-sample differences to the reference. ``display``
    picks the columns (and averages) to print; every value is in ``tables.json`` regardless.
    """

    title: str
    rows: list[str]
    columns: list[str]
    cells: dict[tuple[str, str], list[tuple[str, str, str]]]
    metric: str = "plan_l2_at_avg"
    transfer: bool = False
    note: str = ""
    averages: dict[str, list[str]] = field(default_factory=dict)
    reference_row: str = ""
    reference_column: str = ""
    display: list[str] | None = None


def vanilla_job(model: str, seed: int, preset: Preset, quick: bool = False) -> TrainJob:
    schedule = preset.quick_vanilla if quick else preset.vanilla
    suffix = "_quick" if quick else ""
    return TrainJob(f"vanilla_{model}_s{seed}{suffix}", "vanilla", model, seed, schedule)


def finetune_job(
    method: str, model: str, seed: int, preset: Preset, suffix: str = "", **edits
) -> TrainJob:
    """A fine-tune of the seed's vanilla run; ``vanilla_ft`` is the clean control, with the
    adversarial fine-tunes' schedule and optimizer settings, so only the noise differs."""
    base = "vanilla" if method == "vanilla_ft" else method
    if method == "vanilla_ft":
        edits.setdefault("optimizer", finetune_optimizer(model))
    return TrainJob(
        f"{method}_{model}_s{seed}{suffix}",
        base,
        model,
        seed,
        edits.pop("schedule", preset.finetune),
        init_from=f"vanilla_{model}_s{seed}",
        **edits,
    )


def ma2t_points(model: str) -> dict[str, dict]:
    """The default MA2T budgets of ``model``, from the shipped ``ma2t_<model>.yaml``."""
    cfg = load_config(f"ma2t_{model}")
    return {k: dict(v) for k, v in cfg["model"]["adversary"]["points"].items()}


def finetune_optimizer(model: str) -> dict[str, float]:
    """``lr``, ``weight_decay`` and ``warmup_steps`` of the shipped ``ma2t_<model>.yaml``."""
    cfg = load_config(f"ma2t_{model}")["model"]
    return {k: cfg[k] for k in ("lr", "weight_decay", "warmup_steps")}


def method_jobs(model: str, seed: int, preset: Preset) -> dict[str, TrainJob]:
    jobs = {"vanilla": vanilla_job(model, seed, preset)}
    for method, _ in BASELINES[1:]:
        jobs[method] = finetune_job(method, model, seed, preset)
    return jobs


def eval_of(name: str, model: str, checkpoints: dict[str, str], seed: int, **kw) -> EvalJob:
    return EvalJob(name, model, checkpoints, seed=seed, **kw)


def ma2t_reference(model: str, seed: int, preset: Preset) -> tuple[TrainJob, TrainJob]:
    return vanilla_job(model, seed, preset), finetune_job("ma2t", model, seed, preset)
