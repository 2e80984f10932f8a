"""The ablations of MA2T: fine-tuning epochs, one point's budget, noise points, DWAA, the inner
objective and frozen modules; each against the main MA2T run of the same seed.
"""

from __future__ import annotations

from ma2t_pl.experiments.experiment import (
    PAPER_ATTACK,
    Experiment,
    TableSpec,
    eval_of,
    finetune_job,
    ma2t_points,
    ma2t_reference,
    vanilla_job,
)
from ma2t_pl.experiments.jobs import Job, TrainJob
from ma2t_pl.experiments.presets import Preset, Schedule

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
        vanilla, main = ma2t_reference(model, seed, preset)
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
        vanilla, main = ma2t_reference(model, seed, preset)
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
        vanilla, main = ma2t_reference(model, seed, preset)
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
