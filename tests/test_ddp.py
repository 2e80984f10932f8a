"""MA2T, a baseline (Pinf), vanilla training and (slow) MA2T with the warm-start and free schedules
keep both ranks identical under 2-process DDP (the warm-start noise store included).

Lightning's ``ddp`` relaunches ``sys.argv``, so the fits run in ``tests/harness/ddp_check.py``, started
here as a subprocess; each rank of each mode reports what it gathered from both ranks.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.untouched import untouched

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "tests" / "harness" / "ddp_check.py"
STEPS = 6


CI_MODES = ("ma2t", "pinf", "vanilla")
SCHEDULE_MODES = ("warm_start", "free")  # slow: two more 2-process fits


def run_modes(dataroot: Path, workdir: Path, modes: tuple[str, ...]) -> dict:
    cmd = [sys.executable, str(SCRIPT), f"--dataroot={dataroot}", f"--workdir={workdir}"]
    done = subprocess.run(
        [*cmd, f"--steps={STEPS}", "--interval=2", "--modes", *modes],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    return {
        (mode, rank): json.loads((workdir / f"{mode}_rank{rank}.json").read_text())
        for mode in modes
        for rank in (0, 1)
    }


@pytest.fixture(scope="module")
def reports(small_dataroot: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    return run_modes(small_dataroot, tmp_path_factory.mktemp("ddp"), CI_MODES)


@pytest.fixture(scope="module")
def schedule_reports(small_dataroot: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    return run_modes(small_dataroot, tmp_path_factory.mktemp("ddp_schedules"), SCHEDULE_MODES)


def check_ranks_equal(report: dict, rank: int) -> None:
    assert report["world_size"] == 2 and report["rank"] == rank
    assert report["global_step"] == STEPS and report["steps_equal"]
    assert report["disjoint_samples"] and report["samples"] == 2 * STEPS
    assert report["params_moved"] and report["params_equal"]
    assert report["loss_weights_equal"] and report["dwaa_equal"]


@pytest.mark.parametrize("mode", CI_MODES)
@pytest.mark.parametrize("rank", [0, 1])
def test_both_ranks_end_with_the_same_parameters(reports: dict, mode: str, rank: int):
    check_ranks_equal(reports[mode, rank], rank)


@pytest.mark.slow
@pytest.mark.parametrize("mode", SCHEDULE_MODES)
@pytest.mark.parametrize("rank", [0, 1])
def test_schedules_keep_both_ranks_equal(schedule_reports: dict, mode: str, rank: int):
    check_ranks_equal(schedule_reports[mode, rank], rank)


def test_ma2t_ranks_share_moved_dwaa_weights(reports: dict):
    for rank in (0, 1):
        report = reports["ma2t", rank]
        assert report["dwaa_updates"] == 2  # interval 2: updates at steps 4 and 6
        assert report["loss_weights"] != dict.fromkeys(report["loss_weights"], 1.0)
    assert reports["ma2t", 0]["loss_weights"] == reports["ma2t", 1]["loss_weights"]


@pytest.mark.slow
@pytest.mark.parametrize("rank", [0, 1])
def test_warm_start_store_holds_every_sample_on_both_ranks(
    reports: dict, schedule_reports: dict, rank: int
):
    # batch 2 per rank: each step trains all 4 samples, half on each rank, and a sample moves
    # between ranks with the epoch's shuffle; each rank must hold all 4, identical bit for bit
    report = schedule_reports["warm_start", rank]
    assert report["warm_start_samples"] == 4 and report["warm_start_equal"]
    assert reports["ma2t", rank]["warm_start_samples"] is None


@pytest.mark.parametrize("mode", ["pinf", "vanilla"])
def test_modes_without_dwaa_keep_unit_weights(reports: dict, mode: str):
    report = reports[mode, 0]
    assert report["dwaa_updates"] is None
    assert set(report["loss_weights"].values()) == {1.0}


class _Scenes:
    """A stand-in val dataset: only its scene lengths matter to the DDP check."""

    def __init__(self, lengths: list[int]) -> None:
        self.scene_lengths = lengths

    def __len__(self) -> int:
        return sum(self.scene_lengths)


@pytest.mark.parametrize(
    ("lengths", "world", "empty"),
    [([4], 2, [0]), ([4, 4], 2, None), ([4, 4], 3, [1]), ([3, 3, 3], 2, None), ([4], 1, None)],
)
def test_val_check_names_the_ranks_left_without_a_batch(lengths, world, empty):
    from datamodules.samplers import SceneBlockSampler

    dataset = _Scenes(lengths)
    if empty is None:
        SceneBlockSampler.check_every_rank_has_data(dataset, world)
        return
    with pytest.raises(ValueError, match="data.val_scenes") as err:
        SceneBlockSampler.check_every_rank_has_data(dataset, world)
    assert f"rank(s) {empty}" in str(err.value) and f"DDP with {world} processes" in str(err.value)


def test_two_process_fit_on_a_one_scene_val_split_stops_with_one_clear_message(
    small_dataroot: Path, tmp_path: Path
):
    """Both ranks of ``ma2t fit`` (2-process DDP, validation on, one val scene) stop before the
    first step with the check's message, not Lightning's zero-length error or a dead peer."""
    (tmp_path / "overrides.yaml").write_text(
        "trainer:\n  logger: false\n  enable_progress_bar: false\n  callbacks: []\n"
        "  limit_val_batches: 1\n  num_sanity_val_steps: 0\n"
        "model:\n  model:\n    class_path: ma2t_pl.models.UniADMini\n"
        "    init_args: {dim: 8, bev_size: [8, 8], num_queries: 8, num_map_queries: 4, modes: 2}\n"
    )
    config = REPO / "configs" / "vanilla_uniad_mini.yaml"
    cmd = [
        sys.executable, "-m", "ma2t_pl", "fit", f"--config={config}",
        f"--config={tmp_path / 'overrides.yaml'}", f"--data.dataroot={small_dataroot}",
        "--data.version=v1.0-mini", "--data.val_scenes=1", "--data.batch_size=1",
        "--data.num_workers=0", f"--data.cache_dir={tmp_path / 'cache'}",
        "--trainer.max_steps=2", f"--trainer.default_root_dir={tmp_path}",
        "--trainer.accelerator=cpu", "--trainer.strategy=ddp", "--trainer.devices=2",
    ]  # fmt: skip
    with untouched(small_dataroot):
        done = subprocess.run(
            cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path,
            env={**os.environ, "PYTHONPATH": str(REPO)},
        )  # fmt: skip
    out = done.stdout + done.stderr
    assert done.returncode != 0
    assert "zero length" not in out and "Traceback" not in out, out[-3000:]
    assert out.count("leave rank(s) [0] without a val batch") == 2, out[-3000:]  # both ranks
    assert "data.val_scenes" in out
    assert not list(tmp_path.glob("**/*.ckpt")), "a step ran before the check"
