"""``ma2t evaluate`` and ``ma2t report`` end to end on a real tiny checkpoint (max_steps=2)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from datamodules.synthetic.generate import generate_dataroot
from ma2t_pl.cli import main
from ma2t_pl.evaluation.report import TASK_METRICS
from tests.conftest import SMALL_IMAGE_SIZE
from tests.untouched import untouched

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


def markdown_tables(text: str) -> dict[str, tuple[list[str], dict[str, list[str]]]]:
    """``## title`` -> (column labels, {row name: cells}) of every table in a table.md."""
    tables: dict[str, tuple[list[str], dict[str, list[str]]]] = {}
    title = ""
    for line in text.splitlines():
        if line.startswith("## "):
            title = line[3:]
        elif line.startswith("| ") and title:
            cells = [c.strip() for c in line.strip("|").split("|")]
            if title not in tables:
                tables[title] = (cells[1:], {})
            else:
                tables[title][1][cells[0]] = cells[1:]
    return tables


def check_tables(results: dict, text: str) -> int:
    """Every number of table.md equals its results.json value in the unit its title names."""
    tables = markdown_tables(text)
    checked = {"Planning L2 avg (m), white box (Table I)": "plan_l2_at_avg"}
    checked.update({title: key for title, key, _ in TASK_METRICS if title in tables})
    numbers = 0
    for title, key in checked.items():
        unit = title.split(" (", 1)[1].split(")")[0]
        scale = {"%": 100.0, "m": 1.0, "0-1": 1.0}[unit]
        labels, rows = tables[title]
        for name, model in results["models"].items():
            for label, cell in zip(labels, rows[name], strict=True):
                value = model["attacks"][label]["metrics"].get(key)
                assert cell == ("-" if value is None else f"{value * scale:.2f}"), (title, label)
                numbers += value is not None
    return numbers


def test_table_numbers_are_the_results_in_the_unit_each_title_names(evaluated, tmp_path: Path):
    results, out = evaluated
    assert check_tables(results, (out / "table.md").read_text()) > 10
    # this tiny run has no 3 s targets (collision avg "-"): give it a rate, redraw with ma2t report
    results = json.loads((out / "results.json").read_text())
    results["models"]["vanilla_uniad_mini"]["attacks"]["fgsm"]["metrics"]["plan_col_at_avg"] = (
        0.0417
    )
    (tmp_path / "results.json").write_text(json.dumps(results))
    main(["report", f"--results={tmp_path / 'results.json'}", f"--out={tmp_path}"])
    text = (tmp_path / "table.md").read_text()
    check_tables(results, text)
    assert "| vanilla_uniad_mini | - | 4.17 |" in text.splitlines()  # a fraction, printed in %


@pytest.fixture(scope="module")
def three_scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three scenes of four samples: with --val-scenes=2 the val set spans two scenes."""
    out = tmp_path_factory.mktemp("synth3") / "nuscenes"
    return generate_dataroot(
        out, scenes=3, seed=7, image_size=SMALL_IMAGE_SIZE, version="v1.0-mini", workers=1,
        samples_per_scene=4,
    )  # fmt: skip


def test_input_conditions_run_through_the_cli(checkpoint: Path, three_scenes: Path, tmp_path):
    options = data_options(three_scenes, tmp_path)
    options[2] = "--val-scenes=2"  # two scenes of two batches each
    results = main(
        [
            "evaluate", f"--ckpt={checkpoint}", f"--config={CONFIGS / 'vanilla_uniad_mini.yaml'}",
            *options, "--attacks=clean,camera_shuffle,grey", "--no-progress",
            f"--out={tmp_path / 'eval'}",
        ]
    )  # fmt: skip
    attacks = results["models"]["vanilla_uniad_mini"]["attacks"]
    assert [(k, v["kind"]) for k, v in attacks.items()] == [
        ("clean", "clean"), ("camera_shuffle", "input"), ("grey", "input"),
    ]  # fmt: skip
    for entry in attacks.values():
        assert set(entry["metrics"]) >= METRIC_KEYS and entry["samples"] == 8
    assert "| method | clean | camera_shuffle | grey |" in (tmp_path / "eval/table.md").read_text()


def test_camera_shuffle_over_one_val_scene_is_a_clear_error(checkpoint: Path, small_dataroot):
    message = "camera_shuffle: the evaluated val samples come from"
    with untouched(checkpoint, small_dataroot), pytest.raises(ValueError, match=message):
        main(
            [
                "evaluate", f"--ckpt={checkpoint}", "--model=uniad_mini",
                *data_options(small_dataroot, checkpoint.parents[3]),
                "--attacks=clean,camera_shuffle", "--no-progress",
                f"--out={checkpoint.parents[3] / 'eval-one-scene'}",
            ]
        )  # fmt: skip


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


def test_a_failed_reference_check_writes_the_results_then_exits_1(
    small_dataroot: Path, tmp_path: Path, capsys, monkeypatch
):
    import ma2t_pl.evaluation.cli as evaluation_cli

    failed = {"name": "reference_pgd:m", "passed": False, "detail": "a plain PGD beats it"}
    canned = {
        "settings": {"description": "Attack protocol: paper (...)"},
        "models": {"m": {"attacks": {"clean": {"kind": "clean", "metrics": {}, "seconds": 1.0,
                                               "samples": 1}}}},
        "sanity": [{"name": "steps", "passed": False, "detail": "x"}, failed],
    }  # fmt: skip
    monkeypatch.setattr(evaluation_cli, "evaluate", lambda *args, **kwargs: canned)
    with pytest.raises(SystemExit) as done:
        main(["evaluate", "--ckpt=x.ckpt", "--model=uniad_mini", "--sanity",
              *data_options(small_dataroot, tmp_path), f"--out={tmp_path}"])  # fmt: skip
    assert done.value.code == 1
    assert "SANITY CHECK FAILED: a plain PGD beats it" in capsys.readouterr().err
    assert json.loads((tmp_path / "results.json").read_text()) == canned
    lines = (tmp_path / "table.md").read_text().splitlines()
    assert lines[2] == "> **WARNING: sanity check failed: reference_pgd:m**: a plain PGD beats it"
    assert "_Attack protocol: paper (...)._" in lines


@pytest.mark.slow
def test_sanity_fails_loudly_when_a_plain_pgd_beats_the_evaluation(
    checkpoint: Path, small_dataroot: Path, tmp_path: Path, capsys
):
    """Square with 2 queries is an evaluation a 10-step PGD beats: results are written, then
    exit 1 (on this nearly untrained model FGSM alone does more than the reference)."""
    with pytest.raises(SystemExit) as done:
        main(
            [
                "evaluate", f"--ckpt={checkpoint}", f"--config={CONFIGS / 'vanilla_uniad_mini.yaml'}",
                *data_options(small_dataroot, tmp_path), "--attacks=clean,square", "--square-queries=2",
                "--restarts=1", "--limit-batches=1", "--sanity", "--no-progress", f"--out={tmp_path}",
            ]
        )  # fmt: skip
    assert done.value.code == 1
    assert "SANITY CHECK FAILED: a plain PGD (10 steps of 2/255) beats" in capsys.readouterr().err
    results = json.loads((tmp_path / "results.json").read_text())
    attacks = results["models"]["vanilla_uniad_mini"]["attacks"]
    assert list(attacks) == ["clean", "square", "reference_pgd"]
    assert attacks["reference_pgd"]["kind"] == "reference"
    (check,) = [c for c in results["sanity"] if c["name"].startswith("reference_pgd")]
    assert not check["passed"] and "(square)" in check["detail"]
    lines = (tmp_path / "table.md").read_text().splitlines()
    assert lines[2].startswith("> **WARNING: sanity check failed: reference_pgd:")
    assert results["settings"]["protocol"] == "madry" and results["settings"]["pgd_steps"] == 10
    protocol = "_Attack protocol: madry (Madry et al.'s PGD steps of 2.5 eps / K, K = 10"
    assert any(line.startswith(protocol) for line in lines)
