"""The paper's experiments as lists of jobs, and the table each one reports.

Job names encode what they are (``ma2t_uniad_mini_s0_without-img``), so two experiments that
need the same run share it: the ablations reuse the main table's vanilla and MA2T runs. Every
evaluation of a trained model uses the paper's attack (PGD-linf, budget 0.2 in the paper's units,
5 steps) unless the experiment is about attacks.

=============  ===========================================================================
experiment     what it trains and evaluates
=============  ===========================================================================
quickstart     vanilla UniAD-mini (short), MA2T fine-tune; clean and PGD-linf
main-table     vanilla, vanilla fine-tune, F-AT, P1, P2, Pinf, MA2T per model and seed;
               every white-box attack (Table I) and black-box transfer (Table II)
epochs         MA2T with a checkpoint per epoch, 0 (vanilla) to ``max_epochs``
budgets        one point's budget scaled (0 = point off) with the others at default
points         noise at one point only (w/) and at all but one (w/o)
dwaa           DWAA off, the paper's rule, the reference code's rule
objective      total loss, sub-loss, plan loss as the inner objective
freeze         MA2T with one module's parameters frozen
corruptions    vanilla, Pinf and MA2T under the six natural corruptions
adaptive       vanilla, Pinf and MA2T under the three adaptive attacks
=============  ===========================================================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ma2t_pl.config_files import load_config
from ma2t_pl.evaluation.specs import parse_attacks
from ma2t_pl.experiments.jobs import EvalJob, Job, TrainJob, TransferJob
from ma2t_pl.experiments.presets import Preset, Schedule

WHITE_BOX = "clean,fgsm,mifgsm,pgd_l1,pgd_l2,pgd_linf,autoattack"
TRANSFER_ATTACKS = "fgsm,mifgsm,pgd_l1,pgd_l2,pgd_linf"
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
CORRUPTIONS = ("contrast", "frost", "snow", "gaussian_noise", "shot_noise", "spatter")
ADAPTIVE = "module_wise,sub_loss,plan_targeted"
OTHER_ARCHITECTURE = {"uniad_mini": "vad_mini", "vad_mini": "uniad_mini"}

# Which parameters make up each module of the two shipped models (for the freezing ablation).
FREEZE_GROUPS: dict[str, dict[str, tuple[str, ...]]] = {
    "uniad_mini": {
        "track": ("track", "sdc_query", "det_head"),
        "map": ("map_seg_head", "map_decoder"),
        "motion": ("motion",),
        "occ": ("occ_agent", "occ_time", "occ_attn", "occ_head"),
        "plan": (
            "command_embed", "ego_status_embed", "plan_ego", "plan_agent", "plan_agent_attn",
            "plan_bev_attn", "plan_head",
        ),
    },
    "vad_mini": {
        "det": ("det_queries", "det_head"),
        "map": ("map_decoder", "map_cls", "map_pts", "map_seg_head"),
        "motion": ("motion",),
        "plan": (
            "ego_query", "ego_status_embed", "plan_agent", "plan_agent_attn", "plan_map_attn",
            "plan_head",
        ),
    },
}  # fmt: skip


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


# ------------------------------------------------------------------------------ job builders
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


# ------------------------------------------------------------------------------ experiments
def quickstart(preset: Preset) -> Experiment:
    model, seed = "uniad_mini", preset.seeds[0]
    vanilla = vanilla_job(model, seed, preset, quick=True)
    ma2t = TrainJob(
        f"ma2t_{model}_s{seed}_quick", "ma2t", model, seed, preset.quick_finetune,
        init_from=vanilla.name,
    )  # fmt: skip
    ev = eval_of(
        f"quickstart_{model}_s{seed}", model,
        {"Vanilla": vanilla.name, "MA2T": ma2t.name}, seed, attacks=PAPER_ATTACK,
    )  # fmt: skip
    rows, cols = ["Vanilla", "MA2T"], ["clean", "pgd_linf"]
    cells = {(r, c): [(ev.name, r, c)] for r in rows for c in cols}
    tables = [
        TableSpec(f"Quick start: {model}, planning L2 avg (m)", rows, cols, cells),
        TableSpec(
            f"Quick start: {model}, collision rate avg (%)", rows, cols, cells, "plan_col_at_avg"
        ),
    ]
    return Experiment("quickstart", [vanilla, ma2t, ev], tables)


def main_table(preset: Preset) -> Experiment:
    jobs: list[Job] = []
    tables = []
    for model in preset.models:
        white: dict[tuple[str, str], list] = {}
        black: dict[tuple[str, str], list] = {}
        attack_rows = [a for a in WHITE_BOX.split(",") if a != "clean"] + ["clean"]
        sources = ["Vanilla", "Trad. AT (Pinf)"]
        other = OTHER_ARCHITECTURE[model]
        if preset.transfer_other_architecture:
            sources.append(f"{other} vanilla")
        for seed in preset.seeds:
            runs = method_jobs(model, seed, preset)
            jobs += list(runs.values())
            for method, header in BASELINES:
                ev = eval_of(
                    f"white_{method}_{model}_s{seed}", model, {header: runs[method].name}, seed,
                    attacks=WHITE_BOX, sanity=method == "vanilla",
                )  # fmt: skip
                jobs.append(ev)
                for attack in attack_rows:
                    white.setdefault((attack, header), []).append((ev.name, header, attack))
            jobs.append(
                eval_of(
                    f"figure_{model}_s{seed}",
                    model,
                    {"Vanilla": runs["vanilla"].name, "MA2T": runs["ma2t"].name},
                    seed,
                    attacks=PAPER_ATTACK,
                    figure=True,
                )  # fmt: skip
            )
            source_refs = {
                "Vanilla": (model, runs["vanilla"].name),
                "Trad. AT (Pinf)": (model, runs["pinf"].name),
            }
            if preset.transfer_other_architecture:
                other_vanilla = vanilla_job(other, seed, preset)
                jobs.append(other_vanilla)
                source_refs[f"{other} vanilla"] = (other, other_vanilla.name)
            tr = TransferJob(
                f"transfer_{model}_s{seed}",
                model,
                {header: runs[m].name for m, header in BASELINES},
                source_refs,
                TRANSFER_ATTACKS,
                seed,
            )
            jobs.append(tr)
            for source in sources:
                for _, header in BASELINES:
                    black.setdefault((source, header), []).append((tr.name, header, source))
        headers = [h for _, h in BASELINES]
        averages = {"AT AVG": ["F-AT", "P1", "P2", "Pinf"]}
        tables.append(
            TableSpec(
                f"Table I ({model}): planning L2 avg (m) under white-box attacks",
                attack_rows,
                headers,
                white,
                averages=averages,
                reference_column="MA2T",
            )  # fmt: skip
        )
        tables.append(
            TableSpec(
                f"Table I ({model}): collision rate avg (%) under white-box attacks",
                attack_rows,
                headers,
                white,
                "plan_col_at_avg",
                averages=averages,
            )  # fmt: skip
        )
        tables.append(
            TableSpec(
                f"Table II ({model}): planning L2 avg (m) under black-box transfer "
                "(strongest of the transferred attacks)",
                sources,
                headers,
                black,
                transfer=True,
                averages=averages,
            )  # fmt: skip
        )
        for title, metric in (
            ("minADE (m)", "motion_min_ade"), ("map mIoU", "map_miou"),
            ("occupancy IoU near", "occ_iou_near"), ("AMOTA proxy", "track_amota"),
            ("detection mAP", "det_map"),
        ):  # fmt: skip
            rows = ["pgd_linf", "clean"]
            cells = {k: v for k, v in white.items() if k[0] in rows}
            tables.append(
                TableSpec(f"Other tasks ({model}): {title}", rows, headers, cells, metric)
            )
    return Experiment("main-table", jobs, tables)


def _ma2t_reference(model: str, seed: int, preset: Preset) -> tuple[TrainJob, TrainJob]:
    return vanilla_job(model, seed, preset), finetune_job("ma2t", model, seed, preset)


def epochs(preset: Preset) -> Experiment:
    jobs: list[Job] = []
    cells: dict[tuple[str, str], list] = {}
    model = preset.models[0]
    columns = [str(e) for e in range(preset.max_epochs + 1)]
    for seed in preset.seeds:
        vanilla = vanilla_job(model, seed, preset)
        run = finetune_job(
            "ma2t", model, seed, preset, suffix=f"_epochs{preset.max_epochs}",
            schedule=Schedule(preset.max_epochs, preset.finetune.train_batches),
            every_epoch=True,
        )  # fmt: skip
        checkpoints = {"0": vanilla.name}
        checkpoints.update(
            {str(e): f"{run.name}@epoch-{e - 1:02d}" for e in range(1, len(columns))}
        )
        ev = eval_of(f"epochs_{model}_s{seed}", model, checkpoints, seed, attacks=PAPER_ATTACK)
        jobs += [vanilla, run, ev]
        for attack in ("pgd_linf", "clean"):
            for c in columns:
                cells.setdefault((attack, c), []).append((ev.name, c, attack))
    table = TableSpec(
        f"Planning L2 avg (m) of {model} after e epochs of MA2T fine-tuning",
        ["pgd_linf", "clean"], columns, cells, reference_column=str(preset.finetune.epochs),
    )  # fmt: skip
    return Experiment("epochs", jobs, [table])


def _point_run(model: str, seed: int, preset: Preset, tag: str, points: dict) -> TrainJob:
    return finetune_job("ma2t", model, seed, preset, suffix=f"_{tag}", points=points)


def budgets(preset: Preset) -> Experiment:
    jobs: list[Job] = []
    cells: dict[tuple[str, str], list] = {}
    model = preset.models[0]
    default = ma2t_points(model)
    factors = sorted({0.0, 1.0, *preset.budget_factors})
    columns = [f"x{f:g}" for f in factors]
    for seed in preset.seeds:
        vanilla, main = _ma2t_reference(model, seed, preset)
        jobs += [vanilla, main]
        for point in default:
            refs = {}
            for f, col in zip(factors, columns, strict=True):
                if f == 1.0:
                    refs[col] = main.name
                    continue
                points = {k: dict(v) for k, v in default.items() if k != point or f > 0}
                if f > 0:
                    points[point]["eps"] = default[point]["eps"] * f
                    points[point].pop("step_size", None)
                tag = f"without-{point}" if f == 0 else f"{point}-x{f:g}"
                run = _point_run(model, seed, preset, tag, points)
                jobs.append(run)
                refs[col] = run.name
            ev = eval_of(
                f"budgets_{point}_{model}_s{seed}", model, refs, seed, attacks=PAPER_ATTACK
            )
            jobs.append(ev)
            for col in columns:
                cells.setdefault((point, col), []).append((ev.name, col, "pgd_linf"))
    table = TableSpec(
        f"Planning L2 avg (m) of {model} under PGD-linf, one point's training budget scaled "
        "(x1 = the default budget, x0 = no noise at that point)",
        list(default), columns, cells, reference_column="x1",
        note="default budgets: " + ", ".join(f"{k} {v['eps']:g}" for k, v in default.items()),
    )  # fmt: skip
    return Experiment("budgets", jobs, [table])


def points(preset: Preset) -> Experiment:
    jobs: list[Job] = []
    cells: dict[tuple[str, str], list] = {}
    model = preset.models[0]
    default = ma2t_points(model)
    columns = ["w/", "w/o"]
    for seed in preset.seeds:
        vanilla, main = _ma2t_reference(model, seed, preset)
        jobs += [vanilla, main]
        refs = {"all points": main.name}
        for point in default:
            only = _point_run(model, seed, preset, f"only-{point}", {point: default[point]})
            without = {k: v for k, v in default.items() if k != point}
            rest = _point_run(model, seed, preset, f"without-{point}", without)
            jobs += [only, rest]
            refs[f"w/ {point}"], refs[f"w/o {point}"] = only.name, rest.name
        ev = eval_of(f"points_{model}_s{seed}", model, refs, seed, attacks=PAPER_ATTACK)
        jobs.append(ev)
        for point in default:
            for col in columns:
                cells.setdefault((point, col), []).append((ev.name, f"{col} {point}", "pgd_linf"))
        for col in columns:  # all points = w/ every point = w/o none
            cells.setdefault(("all points", col), []).append((ev.name, "all points", "pgd_linf"))
    table = TableSpec(
        f"Planning L2 avg (m) of {model} under PGD-linf: noise only at a point (w/) or at all "
        "but that point (w/o)",
        [*default, "all points"], columns, cells, reference_row="all points",
    )  # fmt: skip
    return Experiment("points", jobs, [table])


def _variants(
    name: str, preset: Preset, variants: dict[str, dict], title: str, main_label: str
) -> Experiment:
    """MA2T variants of one model (the main run under ``main_label``), clean and PGD-linf."""
    jobs: list[Job] = []
    cells: dict[tuple[str, str], list] = {}
    model = preset.models[0]
    for seed in preset.seeds:
        vanilla, main = _ma2t_reference(model, seed, preset)
        jobs += [vanilla, main]
        refs = {"Vanilla": vanilla.name, main_label: main.name}
        for label, edits in variants.items():
            run = finetune_job("ma2t", model, seed, preset, suffix=f"_{label}", **edits)
            jobs.append(run)
            refs[label] = run.name
        ev = eval_of(f"{name}_{model}_s{seed}", model, refs, seed, attacks=PAPER_ATTACK)
        jobs.append(ev)
        for label in refs:
            for attack in ("clean", "pgd_linf"):
                cells.setdefault((label, attack), []).append((ev.name, label, attack))
    rows = ["Vanilla", main_label, *variants]
    table = TableSpec(
        f"{title} ({model}), planning L2 avg (m)", rows, ["clean", "pgd_linf"], cells,
        reference_row=main_label,
    )  # fmt: skip
    return Experiment(name, jobs, [table])


def dwaa(preset: Preset) -> Experiment:
    variants = {
        "dwaa-off": {"dwaa": {"enabled": False}},
        "dwaa-reference": {"dwaa": {"rule": "reference"}},
    }
    return _variants("dwaa", preset, variants, "DWAA ablation", "dwaa-paper")


def objective(preset: Preset) -> Experiment:
    variants = {f"obj-{o}": {"objective": o} for o in ("sub_loss", "plan")}
    return _variants("objective", preset, variants, "Inner objective", "obj-total")


def freeze(preset: Preset) -> Experiment:
    groups = FREEZE_GROUPS[preset.models[0]]
    variants = {f"freeze-{m}": {"freeze": list(p)} for m, p in groups.items()}
    return _variants("freeze", preset, variants, "MA2T with one module frozen", "MA2T")


def _robustness(name: str, preset: Preset, title: str, **attacks) -> Experiment:
    jobs: list[Job] = []
    cells: dict[tuple[str, str], list] = {}
    model = preset.models[0]
    rows = ["Vanilla", "Pinf", "MA2T"]
    columns: list[str] = []
    for seed in preset.seeds:
        runs = method_jobs(model, seed, preset)
        refs = {
            "Vanilla": runs["vanilla"].name,
            "Pinf": runs["pinf"].name,
            "MA2T": runs["ma2t"].name,
        }
        jobs += [runs["vanilla"], runs["pinf"], runs["ma2t"]]
        ev = eval_of(f"{name}_{model}_s{seed}", model, refs, seed, attacks="clean", **attacks)
        jobs.append(ev)
        columns = [s.label for s in parse_attacks("clean", **attacks)]
        for row in rows:
            for col in columns:
                cells.setdefault((row, col), []).append((ev.name, row, col))
    table = TableSpec(f"{title} ({model}), planning L2 avg (m)", rows, columns, cells)
    return Experiment(name, jobs, [table])


def corruptions(preset: Preset) -> Experiment:
    spec = ",".join(f"{c}:{preset.corruption_severities}" for c in CORRUPTIONS)
    exp = _robustness("corruptions", preset, "Natural corruptions", corruptions=spec)
    full = exp.tables[0]
    averages = {
        f"{c} (mean)": [col for col in full.columns if col.startswith(f"{c}:")] for c in CORRUPTIONS
    }
    summary = TableSpec(
        full.title.replace("Natural corruptions", "Natural corruptions, mean over severities"),
        full.rows, full.columns, full.cells, averages=averages, display=["clean", *averages],
    )  # fmt: skip
    return Experiment(exp.name, exp.jobs, [summary, full])


def adaptive(preset: Preset) -> Experiment:
    exp = _robustness(
        "adaptive", preset, "Adaptive attacks (budget 0.2 per point)", adaptive=ADAPTIVE
    )
    exp.tables[0].reference_row = "MA2T"
    return exp


EXPERIMENTS: dict[str, Callable[[Preset], Experiment]] = {
    "quickstart": quickstart,
    "main-table": main_table,
    "epochs": epochs,
    "budgets": budgets,
    "points": points,
    "dwaa": dwaa,
    "objective": objective,
    "freeze": freeze,
    "corruptions": corruptions,
    "adaptive": adaptive,
}


def get_experiment(name: str, preset: Preset) -> Experiment:
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}, all")
    return EXPERIMENTS[name](preset)


def workspace_root(out: Path | None, preset: Preset) -> Path:
    return Path(out) if out is not None else Path("experiments") / preset.name
