"""An experiment's tables from its evaluation results: values, mean and spread over seeds.

Each cell of a :class:`~ma2t_pl.experiments.experiment.TableSpec` names, per seed, the
results file (an eval job), the checkpoint label in it and the attack label; the cell is the
mean over seeds, with the sample standard deviation when there are several. Transfer cells read
the strongest transferred attack and name it. Missing values print as ``-``; nothing is
interpolated.

A table with a reference row or column also gets a table of paired differences: every
checkpoint of a table is evaluated on the same val samples in the same order, so the per-sample
planning L2 (mean over the valid waypoints, ``plan_l2_per_sample`` of the results) of a cell and
of its reference pair up, and ``mean(x_i - r_i) ± stdev(x_i - r_i) / sqrt(n)`` says whether a
difference is resolved by these samples (pooled over seeds). It does not include the spread
between training seeds; only several seeds show that.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ma2t_pl.experiments.experiment import Experiment, TableSpec
from ma2t_pl.experiments.workspace import Workspace


class ResultsCache:
    """Reads each eval job's results.json once."""

    def __init__(self, ws: Workspace) -> None:
        self.ws = ws
        self._data: dict[str, dict[str, Any]] = {}

    def get(self, job: str) -> dict[str, Any] | None:
        if job not in self._data:
            path = self.ws.evals / job / "results.json"
            if not path.is_file():
                return None
            self._data[job] = json.loads(path.read_text())
        return self._data[job]


def cell_value(
    cache: ResultsCache, spec: TableSpec, job: str, label: str, attack: str
) -> tuple[float | None, str | None]:
    """The metric of one seed's cell, and (transfer tables) the strongest attack's name."""
    results = cache.get(job)
    if results is None or label not in results["models"]:
        return None, None
    model = results["models"][label]
    if spec.transfer:
        entry = model.get("transfer", {}).get(attack)
        if entry is None:
            return None, None
        best = entry["strongest"]
        return entry["attacks"][best]["metrics"].get(spec.metric), best
    entry = model["attacks"].get(attack)
    return (None if entry is None else entry["metrics"].get(spec.metric)), None


def table_values(cache: ResultsCache, spec: TableSpec) -> dict[str, dict[str, dict[str, Any]]]:
    """``values[row][column] = {"mean", "std", "n", "values", "strongest"}``."""
    values: dict[str, dict[str, dict[str, Any]]] = {}
    for row in spec.rows:
        values[row] = {}
        for col in spec.columns:
            seeds = [cell_value(cache, spec, *src) for src in spec.cells.get((row, col), [])]
            numbers = [v for v, _ in seeds if v is not None and math.isfinite(v)]
            values[row][col] = summarise(numbers, [s for _, s in seeds if s])
        for name, members in spec.averages.items():
            means = [values[row][m]["mean"] for m in members if m in values[row]]
            means = [m for m in means if m is not None]
            complete = len(means) == len(members)
            values[row][name] = summarise([statistics.fmean(means)] if complete else [], [])
    return values


def per_sample(cache: ResultsCache, job: str, label: str, attack: str) -> list[float] | None:
    """One seed's per-sample planning L2 of a (non-transfer) cell, or None when not evaluated."""
    results = cache.get(job)
    if results is None or label not in results["models"]:
        return None
    entry = results["models"][label]["attacks"].get(attack)
    return None if entry is None else entry.get("plan_l2_per_sample")


def reference_of(spec: TableSpec, row: str, col: str) -> tuple[str, str] | None:
    """The reference cell a cell is compared with (None: the cell is a reference itself)."""
    if spec.reference_row:
        return None if row == spec.reference_row else (spec.reference_row, col)
    if spec.reference_column:
        return None if col == spec.reference_column else (row, spec.reference_column)
    return None


def paired_differences(
    cache: ResultsCache, spec: TableSpec
) -> dict[str, dict[str, dict[str, Any] | None]]:
    """``diff[row][col] = {"mean", "se", "n"}`` against the reference (None for the reference).

    Seeds pair with the same seed's reference; a seed whose two cells differ in sample count
    (not the same val samples) is left out rather than paired wrongly.
    """
    diffs: dict[str, dict[str, dict[str, Any] | None]] = {}
    for row in spec.rows:
        diffs[row] = {}
        for col in spec.columns:
            ref = reference_of(spec, row, col)
            if ref is None:
                diffs[row][col] = None
                continue
            pooled: list[float] = []
            cell_sources = spec.cells.get((row, col), [])
            ref_sources = spec.cells.get(ref, [])
            for src, ref_src in zip(cell_sources, ref_sources, strict=False):
                x, r = per_sample(cache, *src), per_sample(cache, *ref_src)
                if x and r and len(x) == len(r):
                    pooled += [a - b for a, b in zip(x, r, strict=True)]
            diffs[row][col] = {
                "mean": statistics.fmean(pooled) if pooled else None,
                "se": statistics.stdev(pooled) / math.sqrt(len(pooled))
                if len(pooled) > 1
                else None,
                "n": len(pooled),
            }
    return diffs


def fmt_difference(cell: Mapping[str, Any] | None) -> str:
    """``+0.05 ± 0.02`` (m); ``*`` marks a difference larger than two standard errors."""
    if cell is None:
        return "ref"
    if cell["mean"] is None:
        return "-"
    if cell["se"] is None:
        return f"{cell['mean']:+.2f}"
    mark = "*" if abs(cell["mean"]) > 2 * cell["se"] else ""
    return f"{cell['mean']:+.2f} ± {cell['se']:.2f}{mark}"


def render_differences(spec: TableSpec, diffs: Mapping[str, Mapping[str, Any]]) -> str:
    reference = spec.reference_row or spec.reference_column
    n = max((c["n"] for row in diffs.values() for c in row.values() if c), default=0)
    lines = [
        f"#### Paired difference to {reference} (m): {spec.title}",
        "",
        f"Per-sample planning L2 minus the reference's on the same samples (n = {n}), "
        "mean ± standard error; * = more than two standard errors from 0.",
        "",
        "| | " + " | ".join(spec.columns) + " |",
        "|---" * (len(spec.columns) + 1) + "|",
    ]
    for row in spec.rows:
        cells = [fmt_difference(diffs[row][c]) for c in spec.columns]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def summarise(numbers: list[float], strongest: list[str]) -> dict[str, Any]:
    return {
        "mean": statistics.fmean(numbers) if numbers else None,
        "std": statistics.stdev(numbers) if len(numbers) > 1 else None,
        "n": len(numbers),
        "values": numbers,
        "strongest": sorted(set(strongest)),
    }


def fmt_cell(cell: Mapping[str, Any], percent: bool = False) -> str:
    if cell["mean"] is None:
        return "-"
    scale = 100.0 if percent else 1.0
    text = f"{cell['mean'] * scale:.2f}"
    if cell["std"] is not None:
        text += f" ± {cell['std'] * scale:.2f}"
    if cell["strongest"]:
        text += f" ({'/'.join(cell['strongest'])})"
    return text


def columns_of(spec: TableSpec) -> list[str]:
    """Printed columns: ``display``, or the columns with each average placed before the last
    column (the paper's AVG)."""
    if spec.display is not None:
        return list(spec.display)
    if not spec.averages:
        return list(spec.columns)
    return [*spec.columns[:-1], *spec.averages, spec.columns[-1]]


def protocol_of(cache: ResultsCache, spec: TableSpec) -> str:
    """The attack protocol line of the eval jobs behind a table (``results["settings"]``)."""
    jobs = sorted({src[0] for sources in spec.cells.values() for src in sources})
    found = []
    for job in jobs:
        results = cache.get(job)
        if results is not None:
            found.append((results.get("settings") or {}).get("description") or "not recorded")
    unique = list(dict.fromkeys(found))
    if not unique:
        return ""
    text = unique[0] if len(unique) == 1 else "mixed: " + " | ".join(unique)
    return f"_{text}._" if text.startswith("Attack protocol") else f"_Attack protocol: {text}._"


def render(spec: TableSpec, values: Mapping[str, Mapping[str, Any]], protocol: str = "") -> str:
    percent = spec.metric.startswith("plan_col")
    columns = columns_of(spec)
    lines = [f"### {spec.title}", ""]
    if protocol:
        lines += [protocol, ""]
    if spec.note:
        lines += [spec.note, ""]
    lines.append("| | " + " | ".join(columns) + " |")
    lines.append("|---" * (len(columns) + 1) + "|")
    for row in spec.rows:
        cells = [fmt_cell(values[row][c], percent) for c in columns]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def experiment_report(
    exp: Experiment, ws: Workspace, records: Mapping[str, Mapping[str, Any]]
) -> dict:
    """Markdown and the numbers behind it, for ``<out>/<experiment>/``."""
    cache = ResultsCache(ws)
    tables = []
    markdown = [f"# {exp.name} (preset {ws.preset.name}, seeds {list(ws.preset.seeds)})", ""]
    for spec in exp.tables:
        values = table_values(cache, spec)
        table: dict[str, Any] = {"title": spec.title, "metric": spec.metric, "values": values}
        markdown.append(render(spec, values, protocol_of(cache, spec)))
        if (spec.reference_row or spec.reference_column) and not spec.transfer:
            table["paired_differences"] = diffs = paired_differences(cache, spec)
            markdown.append(render_differences(spec, diffs))
        tables.append(table)
    timing = [{"job": name, "wall_s": r.get("wall_s")} for name, r in records.items()]
    markdown += ["### Wall time per job (s)", "", "| job | wall s |", "|---|---|"]
    markdown += [f"| {t['job']} | {t['wall_s']} |" for t in timing]
    return {"tables": tables, "timing": timing, "markdown": "\n".join(markdown) + "\n"}


def write_experiment_report(
    exp: Experiment, ws: Workspace, records: Mapping[str, Mapping[str, Any]]
) -> Path:
    report = experiment_report(exp, ws, records)
    folder = ws.root / exp.name
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "tables.md").write_text(report["markdown"])
    (folder / "tables.json").write_text(
        json.dumps({k: report[k] for k in ("tables", "timing")}, indent=2) + "\n"
    )
    return folder / "tables.md"
