"""Results JSON -> the paper's tables (Markdown, CSV) and PNG figures.

Tables: Table I (rows: checkpoints, columns: clean and every attack, cells: planning L2 average
in m), one table per task metric in the same layout (the scenario metrics' per ability and per
stop rule where the data has them), Table II (rows: transfer source models,
columns: target checkpoints, cells: planning L2 under the strongest transferred attack, named
in brackets) and the sanity checks, failed ones as a warning at the top. Figures (matplotlib,
Agg): per-sample planning L2 violins per attack and checkpoint, planning L2 over corruption
severity, DWAA weights over training steps (``dwaa/w_<module>`` TensorBoard scalars), per-module
training loss curves of runs with and without DWAA, and one sample's cameras and BEV clean vs
attacked vs defended (:mod:`~ma2t_pl.evaluation.sample_figure`, called by the runner).

Protocol: every table of attacked numbers says, in a line under its title, which attack
protocol made them (``results["settings"]["description"]``: the step rule, ``K``, restarts and
APGD's iterations); results without that record say so.

Units: every table names its unit in its title and prints in it. Distances are in m, rates
(collision, miss, rule violation) in %, scores (mAP, AMOTA, IoU) as fractions 0-1. The results
JSON (and ``metrics.csv``, and ``ma2t validate``'s logs) keep the metrics' own values: rates as
fractions 0-1.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ma2t_pl.metrics.abilities import GROUPS  # noqa: E402

PLAN_METRIC = "plan_l2_at_avg"
PERCENT = 100.0  # a fraction 0-1 printed in %
TASK_METRICS: tuple[tuple[str, str, float], ...] = (
    ("Planning L2 1 s (m)", "plan_l2_at_1s", 1.0),
    ("Planning L2 2 s (m)", "plan_l2_at_2s", 1.0),
    ("Planning L2 3 s (m)", "plan_l2_at_3s", 1.0),
    ("Planning L2 avg (m)", "plan_l2_at_avg", 1.0),
    ("Collision rate avg (%)", "plan_col_at_avg", PERCENT),
    ("minADE (m)", "motion_min_ade", 1.0),
    ("minFDE (m)", "motion_min_fde", 1.0),
    ("Miss rate (%)", "motion_miss_rate", PERCENT),
    ("Map mIoU (0-1)", "map_miou", 1.0),
    ("Occupancy IoU near (0-1)", "occ_iou_near", 1.0),
    ("Occupancy IoU far (0-1)", "occ_iou_far", 1.0),
    ("AMOTA proxy (0-1)", "track_amota", 1.0),
    ("Detection mAP (0-1)", "det_map", 1.0),
    *(
        row
        for group in GROUPS
        for row in (
            (f"Planning L2 avg (m), {group}", f"plan_l2_at_avg/{group}", 1.0),
            (f"Collision rate avg (%), {group}", f"plan_col_at_avg/{group}", PERCENT),
        )
    ),
    ("Red-light violation rate (%)", "plan_rule_violation/red_light", PERCENT),
    ("Stop-sign violation rate (%)", "plan_rule_violation/stop_sign", PERCENT),
)
"""(title with its unit, metric key, factor from the metric's value to the printed unit)."""


# -------------------------------------------------------------------------------- tables
def attack_labels(results: Mapping[str, Any]) -> list[str]:
    """The attack columns in first-seen order over all checkpoints."""
    labels: list[str] = []
    for model in results["models"].values():
        labels += [a for a in model["attacks"] if a not in labels]
    return labels


def metric_table(
    results: Mapping[str, Any], metric: str = PLAN_METRIC, scale: float = 1.0
) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of a Table I-like table of ``metric`` times ``scale`` (None where missing)."""
    labels = attack_labels(results)
    rows = []
    for name, model in results["models"].items():
        row: list[Any] = [name]
        for label in labels:
            entry = model["attacks"].get(label)
            value = None if entry is None else entry["metrics"].get(metric)
            row.append(None if value is None else value * scale)
        rows.append(row)
    return ["method", *labels], rows


def transfer_table(results: Mapping[str, Any]) -> tuple[list[str], list[list[Any]]]:
    """Table II: rows sources, columns targets, cells ``value (strongest attack)``."""
    targets = [t for t, m in results["models"].items() if m.get("transfer")]
    sources: list[str] = []
    for t in targets:
        sources += [s for s in results["models"][t]["transfer"] if s not in sources]
    rows = []
    for source in sources:
        row: list[Any] = [source]
        for t in targets:
            entry = results["models"][t]["transfer"].get(source)
            if entry is None:
                row.append(None)
                continue
            best = entry["strongest"]
            value = entry["attacks"][best]["metrics"].get(PLAN_METRIC)
            row.append(f"{_fmt(value)} ({best})")
        rows.append(row)
    return ["source", *targets], rows


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.2f}" if isinstance(value, float) else str(value)


def markdown(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def sanity_lines(results: Mapping[str, Any]) -> list[str]:
    """Failed checks as loud warnings first, then every check."""
    checks = results.get("sanity")
    if not checks:
        return []
    failed = [c for c in checks if not c["passed"]]
    # a plain PGD beating the evaluation first: the numbers below overstate robustness
    failed.sort(key=lambda c: not c["name"].startswith("reference_pgd"))
    lines = [f"> **WARNING: sanity check failed: {c['name']}**: {c['detail']}" for c in failed]
    if failed:
        lines.append("")
    lines += ["## Sanity checks", ""]
    lines += [f"- {'PASS' if c['passed'] else 'FAIL'} `{c['name']}`: {c['detail']}" for c in checks]
    return lines


def timing_table(results: Mapping[str, Any]) -> tuple[list[str], list[list[Any]]]:
    labels = attack_labels(results)
    rows = []
    for name, model in results["models"].items():
        row: list[Any] = [name]
        for label in labels:
            entry = model["attacks"].get(label)
            row.append(
                None if entry is None else f"{entry['seconds'] / max(entry['samples'], 1):.2f}"
            )
        rows.append(row)
    return ["method", *labels], rows


def protocol_line(results: Mapping[str, Any]) -> str:
    """The attack protocol of ``results``, as the line under every table's title."""
    description = (results.get("settings") or {}).get("description")
    if not description:
        return "_Attack protocol: not recorded (results written before protocols were)._"
    return f"_{description}._"


def tables_markdown(results: Mapping[str, Any]) -> str:
    failed = [line for line in sanity_lines(results) if line.startswith("> **WARNING")]
    protocol = protocol_line(results)
    parts = ["# Robustness evaluation", ""]
    if failed:
        parts += [*failed, ""]
    parts += ["## Planning L2 avg (m), white box (Table I)", "", protocol, ""]
    parts.append(markdown(*metric_table(results)))
    if any(m.get("transfer") for m in results["models"].values()):
        parts += ["", "## Planning L2 avg (m), black box (Table II)", "", protocol, ""]
        parts.append(markdown(*transfer_table(results)))
    for title, key, scale in TASK_METRICS:
        header, rows = metric_table(results, key, scale)
        if all(v is None for row in rows for v in row[1:]):
            continue
        parts += ["", f"## {title}", "", protocol, "", markdown(header, rows)]
    parts += ["", "## Seconds per sample (s)", "", markdown(*timing_table(results))]
    sanity = sanity_lines(results)
    if sanity:
        parts += ["", *[line for line in sanity if not line.startswith("> **WARNING")]]
    return "\n".join(parts).replace("\n\n\n", "\n\n") + "\n"


def write_tables(results: Mapping[str, Any], out: Path) -> list[Path]:
    """``table.md`` (every table), ``table.csv`` (Table I) and ``metrics.csv`` (long form)."""
    out.mkdir(parents=True, exist_ok=True)
    md = out / "table.md"
    md.write_text(tables_markdown(results))
    wide = out / "table.csv"
    header, rows = metric_table(results)
    with wide.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows([["" if v is None else v for v in row] for row in rows])
    long = out / "metrics.csv"
    with long.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["model", "setting", "source", "attack", "metric", "value"])
        for name, model in results["models"].items():
            blocks = [("white_box", "", model["attacks"])]
            blocks += [("transfer", s, t["attacks"]) for s, t in model.get("transfer", {}).items()]
            for setting, source, attacks in blocks:
                for label, entry in attacks.items():
                    for metric, value in entry["metrics"].items():
                        writer.writerow([name, setting, source, label, metric, value])
    return [md, wide, long]


# ------------------------------------------------------------------------------- figures
def merge_results(paths: Sequence[Path]) -> dict[str, Any]:
    """Several results files as one; checkpoint names get the file's folder name on a clash."""
    merged: dict[str, Any] = {"models": {}, "sanity": []}
    descriptions: list[str] = []
    for path in paths:
        if not path.is_file():
            raise FileNotFoundError(f"results file {path} does not exist")
        data = json.loads(path.read_text())
        if "models" not in data:
            raise ValueError(f"{path}: not an 'ma2t evaluate' results file (no 'models')")
        for name, model in data["models"].items():
            key = name if name not in merged["models"] else f"{path.parent.name}/{name}"
            merged["models"][key] = model
        merged["sanity"] += data.get("sanity") or []
        description = (data.get("settings") or {}).get("description")
        descriptions.append(description or f"{path}: protocol not recorded")
    unique = list(dict.fromkeys(descriptions))
    if unique:
        text = unique[0] if len(unique) == 1 else "mixed protocols: " + " | ".join(unique)
        merged["settings"] = {"description": text}
    return merged


def plot_violin(results: Mapping[str, Any], path: Path) -> Path:
    """Per-sample planning L2 per attack, one violin per checkpoint."""
    labels = attack_labels(results)
    names = list(results["models"])
    fig, ax = plt.subplots(figsize=(max(6, 1.4 * len(labels) * max(1, len(names)) / 2), 4))
    width = 0.8 / max(1, len(names))
    for k, name in enumerate(names):
        attacks = results["models"][name]["attacks"]
        data, pos = [], []
        for i, label in enumerate(labels):
            values = attacks.get(label, {}).get("plan_l2_per_sample") or []
            if values:
                data.append(values)
                pos.append(i + (k - (len(names) - 1) / 2) * width)
        if data:
            parts = ax.violinplot(data, positions=pos, widths=width * 0.9, showmeans=True)
            for body in parts["bodies"]:
                body.set_facecolor(f"C{k}")
            ax.plot([], [], color=f"C{k}", label=name)
    ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right")
    ax.set_ylabel("planning L2 per sample (m)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_corruptions(results: Mapping[str, Any], path: Path) -> Path | None:
    """Planning L2 over severity per corruption (``name:severity`` labels); None if none ran."""
    series: dict[tuple[str, str], list[tuple[int, float]]] = {}
    for model_name, model in results["models"].items():
        for label, entry in model["attacks"].items():
            if entry.get("kind") != "corruption" or entry["metrics"].get(PLAN_METRIC) is None:
                continue
            name, _, severity = label.partition(":")
            series.setdefault((name, model_name), []).append(
                (int(severity), entry["metrics"][PLAN_METRIC])
            )
    if not series:
        return None
    corruptions = sorted({c for c, _ in series})
    fig, axes = plt.subplots(
        1, len(corruptions), figsize=(3.5 * len(corruptions), 3), squeeze=False
    )
    for ax, corruption in zip(axes[0], corruptions, strict=True):
        for (c, model_name), points in sorted(series.items()):
            if c == corruption:
                xs, ys = zip(*sorted(points), strict=True)
                ax.plot(xs, ys, marker="o", label=model_name)
        ax.set_title(corruption)
        ax.set_xlabel("severity")
        ax.set_ylabel("planning L2 avg (m)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def read_scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the TensorBoard event files under ``run`` (``tag -> [(step, value)]``)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folders = sorted({f.parent for f in Path(run).rglob("events.out.tfevents.*")})
    if not folders:
        raise FileNotFoundError(f"no TensorBoard event files under {run}")
    scalars: dict[str, list[tuple[int, float]]] = {}
    for folder in folders:
        acc = EventAccumulator(str(folder), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            scalars.setdefault(tag, []).extend((e.step, e.value) for e in acc.Scalars(tag))
    return {tag: sorted(points) for tag, points in scalars.items()}


def plot_dwaa(runs: Mapping[str, Mapping[str, list]], path: Path) -> Path | None:
    """DWAA weight of every module over the training steps, one panel per run that has them."""
    runs = {n: s for n, s in runs.items() if any(t.startswith("dwaa/w_") for t in s)}
    if not runs:
        return None
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 3.5), squeeze=False)
    for ax, (name, scalars) in zip(axes[0], runs.items(), strict=True):
        for tag in sorted(t for t in scalars if t.startswith("dwaa/w_")):
            steps, values = zip(*scalars[tag], strict=True)
            ax.plot(steps, values, label=tag.removeprefix("dwaa/w_"))
        ax.set_title(f"DWAA weights: {name}")
        ax.set_xlabel("step")
        ax.set_ylabel("module weight")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_module_losses(runs: Mapping[str, Mapping[str, list]], path: Path) -> Path | None:
    """``train/loss_<module>`` per module (one panel each), a line per run, DWAA runs marked."""
    modules = sorted(
        {
            t.removeprefix("train/loss_")
            for s in runs.values()
            for t in s
            if t.startswith("train/loss_")
        }
    )
    if not modules:
        return None
    fig, axes = plt.subplots(1, len(modules), figsize=(3.5 * len(modules), 3), squeeze=False)
    for ax, module in zip(axes[0], modules, strict=True):
        for name, scalars in runs.items():
            points = scalars.get(f"train/loss_{module}")
            if points:
                dwaa = any(t.startswith("dwaa/w_") for t in scalars)
                steps, values = zip(*points, strict=True)
                ax.plot(steps, values, label=f"{name} ({'with' if dwaa else 'without'} DWAA)")
        ax.set_title(module)
        ax.set_xlabel("step")
        ax.set_yscale("log")
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_report(result_files: Sequence[Path], out: Path, runs: Sequence[Path] = ()) -> list[Path]:
    """Tables and every figure the inputs allow; returns the files written."""
    results = merge_results(result_files)
    written = write_tables(results, out)
    written.append(plot_violin(results, out / "plan_l2_violin.png"))
    optional = [plot_corruptions(results, out / "corruptions.png")]
    if runs:
        scalars = {_run_label(r): read_scalars(r) for r in runs}
        optional += [
            plot_dwaa(scalars, out / "dwaa_weights.png"),
            plot_module_losses(scalars, out / "module_losses.png"),
        ]
    return written + [p for p in optional if p is not None]


def _run_label(run: Path) -> str:
    run = Path(run)
    return f"{run.parent.name}/{run.name}" if run.name.startswith("version_") else run.name
