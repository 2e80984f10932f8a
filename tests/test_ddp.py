"""MA2T, a baseline (Pinf) and vanilla training keep both ranks identical under 2-process DDP.

Lightning's ``ddp`` relaunches ``sys.argv``, so the fits run in ``scripts/ddp_check.py``, started
here as a subprocess; each rank of each mode reports what it gathered from both ranks.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "ddp_check.py"
STEPS = 6


@pytest.fixture(scope="module")
def reports(small_dataroot: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    workdir = tmp_path_factory.mktemp("ddp")
    cmd = [sys.executable, str(SCRIPT), f"--dataroot={small_dataroot}", f"--workdir={workdir}"]
    done = subprocess.run(
        [*cmd, f"--steps={STEPS}", "--interval=2"], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return {
        (mode, rank): json.loads((workdir / f"{mode}_rank{rank}.json").read_text())
        for mode in ("ma2t", "pinf", "vanilla")
        for rank in (0, 1)
    }


@pytest.mark.parametrize("mode", ["ma2t", "pinf", "vanilla"])
@pytest.mark.parametrize("rank", [0, 1])
def test_both_ranks_end_with_the_same_parameters(reports: dict, mode: str, rank: int):
    report = reports[mode, rank]
    assert report["world_size"] == 2 and report["rank"] == rank
    assert report["global_step"] == STEPS and report["steps_equal"]
    assert report["disjoint_samples"] and report["samples"] == 2 * STEPS
    assert report["params_moved"] and report["params_equal"]
    assert report["loss_weights_equal"] and report["dwaa_equal"]


def test_ma2t_ranks_share_moved_dwaa_weights(reports: dict):
    for rank in (0, 1):
        report = reports["ma2t", rank]
        assert report["dwaa_updates"] == 2  # interval 2: updates at steps 4 and 6
        assert report["loss_weights"] != dict.fromkeys(report["loss_weights"], 1.0)
    assert reports["ma2t", 0]["loss_weights"] == reports["ma2t", 1]["loss_weights"]


@pytest.mark.parametrize("mode", ["pinf", "vanilla"])
def test_modes_without_dwaa_keep_unit_weights(reports: dict, mode: str):
    report = reports[mode, 0]
    assert report["dwaa_updates"] is None
    assert set(report["loss_weights"].values()) == {1.0}
