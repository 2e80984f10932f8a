"""``ma2t evaluate`` and ``ma2t report`` end to end on a real tiny checkpoint (max_steps=2)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from ma2t_pl.cli import main

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
METRIC_KEYS = {
    "plan_l2_at_1s", "plan_l2_at_2s", "plan_l2_at_3s", "plan_l2_at_avg", "plan_col_at_avg",
    "motion_min_ade", "motion_min_fde", "motion_miss_rate", "map_miou", "occ_iou_near",
    "occ_iou_far", "track_amota", "det_map",
}  # fmt: skip


def data_options(root: Path, tmp: Path) -> list[str]:
    return [
        f"--dataroot={root}", "--version=v1.0-mini", "--val-scenes=1", "--batch-size=2",
        "--num-workers=0", f"--cache-dir={tmp / 'cache'}",
    ]  # fmt: skip


@pytest.fixture(scope="module")
def checkpoint(small_dataroot: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("evaluate")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp)
        main(
            [
                "fit",
                f"--config={CONFIGS / 'vanilla_uniad_mini.yaml'}",
                f"--data.dataroot={small_dataroot}",
                "--data.version=v1.0-mini",
                "--data.val_scenes=1",
                "--data.batch_size=2",
                "--data.num_workers=0",
                f"--data.cache_dir={tmp / 'cache'}",
                "--trainer.max_steps=2",
                "--trainer.limit_val_batches=1",
                "--trainer.enable_progress_bar=false",
            ]
        )
    return tmp / "runs/vanilla_uniad_mini/checkpoints/last.ckpt"


@pytest.fixture(scope="module")
def evaluated(checkpoint: Path, small_dataroot: Path) -> tuple[dict, Path]:
    out = checkpoint.parents[3] / "eval"
    results = main(
        [
            "evaluate",
            f"--ckpt={checkpoint}",
            f"--config={CONFIGS / 'vanilla_uniad_mini.yaml'}",
            *data_options(small_dataroot, checkpoint.parents[3]),
            "--attacks=clean,fgsm",
            "--restarts=1",
            "--limit-batches=1",
            f"--transfer-from={checkpoint}",
            "--no-progress",
            f"--out={out}",
        ]
    )
    return results, out


def test_results_json_has_every_metric_per_attack(evaluated):
    results, out = evaluated
    assert json.loads((out / "results.json").read_text()) == results
    model = results["models"]["vanilla_uniad_mini"]
    assert model["model_class"] == "ma2t_pl.models.uniad_mini.UniADMini"
    assert list(model["attacks"]) == ["clean", "fgsm"]
    for entry in model["attacks"].values():
        assert set(entry["metrics"]) >= METRIC_KEYS
        assert entry["samples"] == 2 and entry["seconds"] > 0
    fgsm = model["attacks"]["fgsm"]
    assert fgsm["damage"] >= fgsm["clean_damage"]


def test_transfer_from_the_model_itself_reproduces_its_white_box_result(evaluated):
    results, out = evaluated
    model = results["models"]["vanilla_uniad_mini"]
    transfer = model["transfer"]["vanilla_uniad_mini"]
    assert transfer["strongest"] == "fgsm"
    assert len(list((out / "transfer/vanilla_uniad_mini/fgsm").glob("*.npy"))) == 2
    white = model["attacks"]["fgsm"]["plan_l2_per_sample"]
    black = transfer["attacks"]["fgsm"]["plan_l2_per_sample"]
    assert black == pytest.approx(white, abs=1e-4)


def test_tables_are_written(evaluated):
    _, out = evaluated
    lines = (out / "table.md").read_text().splitlines()
    assert "| method | clean | fgsm |" in lines
    assert any(line.startswith("| vanilla_uniad_mini |") for line in lines)
    with (out / "table.csv").open() as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["method", "clean", "fgsm"] and rows[1][0] == "vanilla_uniad_mini"


def test_report_command_writes_markdown_csv_and_png(evaluated, tmp_path: Path):
    _, out = evaluated
    written = main(["report", f"--results={out / 'results.json'}", f"--out={tmp_path}"])
    assert {p.name for p in written} >= {"table.md", "table.csv", "plan_l2_violin.png"}
    assert (tmp_path / "plan_l2_violin.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--attacks=clean,pgd"], "unknown attack 'pgd'"),
        (["--model=uniad_mini", "--config=x.yaml"], "--config or --model, not both"),
        (["--steps=0"], "must be an integer >= 1"),
    ],
)
def test_bad_options_are_named(options, message, tmp_path: Path, capsys):
    with pytest.raises(SystemExit):
        main(["evaluate", "--ckpt=a.ckpt", f"--out={tmp_path}", *options])
    assert message in capsys.readouterr().err
