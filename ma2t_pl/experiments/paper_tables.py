"""The paper's main tables: the quick start, and Tables I and II with the other tasks' figures.

Table I: every method under every white-box attack; Table II: the same methods under black-box
transfer from a vanilla model, a traditionally trained one (Pinf) and, if the preset says so, the
other architecture's vanilla model.
"""

from __future__ import annotations

from ma2t_pl.experiments.experiment import (
    BASELINES,
    PAPER_ATTACK,
    Experiment,
    TableSpec,
    eval_of,
    method_jobs,
    vanilla_job,
)
from ma2t_pl.experiments.jobs import Job, TrainJob, TransferJob
from ma2t_pl.experiments.presets import Preset

WHITE_BOX = "clean,fgsm,mifgsm,pgd_l1,pgd_l2,pgd_linf,autoattack"
TRANSFER_ATTACKS = "fgsm,mifgsm,pgd_l1,pgd_l2,pgd_linf"


OTHER_ARCHITECTURE = {"uniad_mini": "vad_mini", "vad_mini": "uniad_mini"}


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
