"""Robustness beyond the training attack: natural corruptions and adaptive attacks, on the
vanilla, Pinf and MA2T runs of the main table.
"""

from __future__ import annotations

from ma2t_pl.evaluation.specs import parse_attacks
from ma2t_pl.experiments.experiment import Experiment, TableSpec, eval_of, method_jobs
from ma2t_pl.experiments.jobs import Job
from ma2t_pl.experiments.presets import Preset

CORRUPTIONS = ("contrast", "frost", "snow", "gaussian_noise", "shot_noise", "spatter")
ADAPTIVE = "module_wise,sub_loss,plan_targeted"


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
