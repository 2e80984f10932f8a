"""Report tables laid out like the paper's Tables I/II, and the PNG figures."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import torch
from torch.utils.tensorboard import SummaryWriter

from ma2t_pl.evaluation.report import (
    metric_table,
    tables_markdown,
    transfer_table,
    write_report,
)
from ma2t_pl.evaluation.sample_figure import SamplePanel, draw_sample
from ma2t_pl.models import UniADMini
from tests.fake_batch import make_batch

PNG = b"\x89PNG\r\n\x1a\n"
UNITS = {"m", "%", "0-1", "s"}  # what a table title may name as its unit


def entry(kind: str, l2: float, ade: float = 1.0) -> dict:
    return {
        "kind": kind,
        "metrics": {"plan_l2_at_avg": l2, "motion_min_ade": ade},
        "damage": None,
        "clean_damage": None,
        "samples": 2,
        "forwards": 0,
        "seconds": 1.0,
        "plan_l2_per_sample": [l2 - 0.1, l2 + 0.1],
    }


def results() -> dict:
    def model(clean: float, pgd: float, transfer: dict) -> dict:
        attacks = {
            "clean": entry("clean", clean),
            "pgd_linf": entry("image", pgd, ade=2.0),
            "contrast:1": entry("corruption", round(clean + 0.1, 2)),
            "contrast:2": entry("corruption", round(clean + 0.3, 2)),
        }
        return {"attacks": attacks, "transfer": transfer}

    black = {
        "attacks": {"fgsm": entry("transfer", 1.3), "pgd_linf": entry("transfer", 1.6)},
        "strongest": "pgd_linf",
    }
    return {
        "models": {"vanilla": model(1.08, 2.43, {}), "ma2t": model(1.28, 1.72, {"vanilla": black})},
        "sanity": [
            {"name": "budget", "passed": True, "detail": "fine", "values": {}},
            {"name": "unbounded", "passed": False, "detail": "too weak", "values": {}},
        ],
    }


def test_table_one_rows_are_methods_and_columns_are_attacks():
    header, rows = metric_table(results())
    assert header == ["method", "clean", "pgd_linf", "contrast:1", "contrast:2"]
    assert rows == [["vanilla", 1.08, 2.43, 1.18, 1.38], ["ma2t", 1.28, 1.72, 1.38, 1.58]]
    assert metric_table(results(), "motion_min_ade")[1][0][1:3] == [1.0, 2.0]


def test_table_two_reports_the_strongest_transfer_per_source():
    assert transfer_table(results()) == (["source", "ma2t"], [["vanilla", "1.60 (pgd_linf)"]])


def test_markdown_puts_failed_sanity_checks_first():
    text = tables_markdown(results())
    lines = text.splitlines()
    assert lines[2] == "> **WARNING: sanity check failed: unbounded**: too weak"
    assert "| method | clean | pgd_linf | contrast:1 | contrast:2 |" in lines
    assert "| vanilla | 1.08 | 2.43 | 1.18 | 1.38 |" in lines
    assert "| vanilla | 1.60 (pgd_linf) |" in lines
    assert "- FAIL `unbounded`: too weak" in lines and "- PASS `budget`: fine" in lines


def test_report_writes_tables_and_figures(tmp_path: Path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps(results()))
    run = tmp_path / "runs" / "ma2t" / "version_0"
    writer = SummaryWriter(str(run))
    for step in range(3):
        writer.add_scalar("dwaa/w_plan", 1.0 + step, step)
        writer.add_scalar("train/loss_plan", 2.0 / (step + 1), step)
    writer.close()
    written = write_report([path], tmp_path / "out", [run])
    names = sorted(p.name for p in written)
    assert names == [
        "corruptions.png", "dwaa_weights.png", "metrics.csv", "module_losses.png",
        "plan_l2_violin.png", "table.csv", "table.md",
    ]  # fmt: skip
    for p in written:
        if p.suffix == ".png":
            assert p.read_bytes()[:8] == PNG
    with (tmp_path / "out" / "table.csv").open() as f:
        assert list(csv.reader(f))[1] == ["vanilla", "1.08", "2.43", "1.18", "1.38"]
    with (tmp_path / "out" / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    transfer = [r for r in rows if r["setting"] == "transfer" and r["metric"] == "plan_l2_at_avg"]
    assert {(r["model"], r["source"], r["attack"], r["value"]) for r in transfer} == {
        ("ma2t", "vanilla", "fgsm", "1.3"),
        ("ma2t", "vanilla", "pgd_linf", "1.6"),
    }


def test_sample_figure_draws_cameras_and_bev(tmp_path: Path):
    torch.manual_seed(0)
    batch = make_batch(1, image_size=(32, 18))
    with torch.no_grad():
        out = UniADMini(dim=16).eval()(batch).outputs
    panels = [
        SamplePanel("clean", batch["img"][0], out),
        SamplePanel("attacked", batch["img"][0], out),
    ]
    png = draw_sample(tmp_path / "sample.png", batch, panels)
    assert png.read_bytes()[:8] == PNG


def test_rates_print_in_percent_and_every_title_names_its_unit():
    data = results()
    data["models"]["vanilla"]["attacks"]["clean"]["metrics"]["plan_col_at_avg"] = 0.0417
    data["models"]["vanilla"]["attacks"]["clean"]["metrics"]["plan_rule_violation/red_light"] = 0.5
    lines = tables_markdown(data).splitlines()
    collision = lines.index("## Collision rate avg (%)")
    assert lines[collision + 2].startswith("_Attack protocol: ")  # every table says it
    assert lines[collision + 6].startswith("| vanilla | 4.17 |")  # 0.0417 -> 4.17 %
    red = lines.index("## Red-light violation rate (%)")
    assert lines[red + 6].startswith("| vanilla | 50.00 |")
    titles = [line for line in lines if line.startswith("## ") and "Sanity" not in line]
    assert all(t.split(" (", 1)[-1].split(")")[0] in UNITS for t in titles), titles
