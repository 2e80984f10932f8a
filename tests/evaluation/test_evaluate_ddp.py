"""``evaluate`` gives the same numbers in one process and under 2-process DDP (gloo, CPU).

Lightning's ``ddp`` relaunches ``sys.argv``, so both runs happen in
``tests/harness/evaluate_ddp_check.py``, started here as a subprocess; its rank 0 reports both results
documents and their differences. Three val scenes of three samples, batches of three: rank 0
gets one scene (one batch), rank 1 two, and nine samples do not split evenly over two ranks, so
a sampler that pads ranks to equal length (``DistributedSampler``) would show as a tenth sample.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from datamodules.synthetic.generate import generate_dataroot
from tests.conftest import SMALL_IMAGE_SIZE

SCRIPT = Path(__file__).resolve().parents[1] / "harness" / "evaluate_ddp_check.py"
ATTACKS = ["clean", "fgsm", "pgd_linf", "module_wise"]
SAMPLES = 9  # 3 val scenes x 3 samples


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("evaluate_ddp")
    root = generate_dataroot(
        tmp / "nuscenes", scenes=4, seed=7, image_size=SMALL_IMAGE_SIZE, version="v1.0-mini",
        workers=1, samples_per_scene=3,
    )  # fmt: skip
    cmd = [
        sys.executable, str(SCRIPT), f"--dataroot={root}", f"--workdir={tmp / 'work'}",
        "--val-scenes=3", "--batch-size=3", "--steps=2",
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads((tmp / "work" / "report.json").read_text())


def attacks(report: dict, run: str) -> dict:
    return report[run]["models"]["tiny"]["attacks"]


def test_ddp_numbers_equal_single_process_numbers(report: dict):
    assert report["world_size"] == 2
    assert report["mismatches"] == []
    assert report["ranks_equal"]
    single, ddp = attacks(report, "single"), attacks(report, "ddp")
    assert list(single) == list(ddp) == ATTACKS
    for label in ATTACKS:
        assert ddp[label]["metrics"] == single[label]["metrics"]
        assert ddp[label]["plan_l2_per_sample"] == single[label]["plan_l2_per_sample"]


@pytest.mark.parametrize("run", ["single", "ddp"])
def test_every_sample_counts_once(report: dict, run: str):
    for entry in attacks(report, run).values():
        assert entry["samples"] == SAMPLES
        assert len(entry["plan_l2_per_sample"]) == SAMPLES
        assert entry["seconds"] > 0


@pytest.mark.parametrize("run", ["single", "ddp"])
def test_attacks_change_the_numbers(report: dict, run: str):
    results = attacks(report, run)
    clean = results["clean"]
    assert clean["damage"] is None and clean["forwards"] == 0
    assert clean["metrics"]["map_miou"] is not None
    for label in ATTACKS[1:]:
        entry = results[label]
        assert entry["damage"] != entry["clean_damage"]
        assert entry["plan_l2_per_sample"] != clean["plan_l2_per_sample"]
        # the other tasks move too (which of them depends on the scenes the tiny data holds)
        tasks = ("map_miou", "occ_iou_near", "occ_iou_far")
        assert any(entry["metrics"][k] != clean["metrics"][k] for k in tasks), label
    for label in ("fgsm", "pgd_linf"):  # the clean image is a candidate of the image attacks
        assert results[label]["damage"] > results[label]["clean_damage"]
        assert results[label]["forwards"] > 0


def test_ddp_misuses_fail_with_a_clear_error(report: dict):
    errors = report["errors"]
    assert errors["limit_batches"].startswith("limit_batches=1 with 2 processes")
    # the datamodule refuses first, on every rank, when it hands out the val loader
    assert "leave rank(s) [0] without a val batch" in errors["empty_rank"]
    assert "data.val_scenes" in errors["empty_rank"]
