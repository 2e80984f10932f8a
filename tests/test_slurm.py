"""``slurm/train_cpu.sbatch`` on a real SLURM: 2-task DDP, SIGUSR1, hpc checkpoint, requeue, resume.

Slow (a few minutes), run by hand on a machine with SLURM (``slurm/setup_local_cluster.sh`` makes
a one-node cluster): ``pytest -m slow tests/test_slurm.py``. The job trains MA2T (tiny model,
DWAA interval 2) for ``MAX_STEPS`` steps; once it has done a few, ``scancel -s USR1`` makes
Lightning save ``hpc_ckpt_1.ckpt`` and requeue the job. The requeued job is started at once
(``scontrol update StartTime=now`` skips SLURM's BeginTime delay), restores the hpc checkpoint
by itself (the template passes no ``--ckpt_path``) and must start from the checkpoint's global
step and DWAA state and end at ``MAX_STEPS``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import pytest
import torch

from callbacks.dwaa import DWAA
from tests import tiny_fit

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(shutil.which("sbatch") is None, reason="needs SLURM (sbatch)"),
]

REPO = Path(__file__).resolve().parents[1]
MAX_STEPS = 24
SIGNAL_AT_STEP = 4


class RecordRun(pl.Callback):
    """Writes, per SLURM restart and rank, the step and DWAA state a fit starts and ends with."""

    def __init__(self, out: str) -> None:
        self.out = Path(out)

    def _write(self, trainer: pl.Trainer, what: str) -> None:
        dwaa = next(c for c in trainer.callbacks if isinstance(c, DWAA))
        restart = os.environ.get("SLURM_RESTART_COUNT", "0")
        record = {"global_step": trainer.global_step, "dwaa": dwaa.state_dict()}
        path = self.out / f"{what}_{restart}_rank{trainer.global_rank}.json"
        path.write_text(json.dumps(record))

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._write(trainer, "start")

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_rank == 0:
            (self.out / "progress").write_text(str(trainer.global_step))

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._write(trainer, "end")


def overrides(out: Path) -> str:
    return tiny_fit.overrides(
        "    - class_path: lightning.pytorch.callbacks.ModelCheckpoint\n"
        f"      init_args: {{dirpath: {out / 'checkpoints'}, monitor: null, save_top_k: 0, "
        "save_last: true}\n"
        "    - class_path: callbacks.DWAA\n"
        "      init_args: {interval: 2}\n"
        "    - class_path: tests.test_slurm.RecordRun\n"
        f"      init_args: {{out: {out}}}\n",
        trainer="  max_epochs: -1\n",
    )


def squeue_state(job: str) -> str:
    out = subprocess.run(
        ["squeue", "-h", "-j", job, "-o", "%T"], capture_output=True, text=True, check=False
    )
    return out.stdout.strip()


def wait_for(predicate: Any, timeout: float, what: str, log: Path) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            tail = log.read_text()[-3000:] if log.exists() else "(no job output)"
            raise AssertionError(f"timed out waiting for {what}; job output:\n{tail}")
        time.sleep(1)


def test_usr1_checkpoints_requeues_and_resumes(small_dataroot: Path, tmp_path: Path):
    if subprocess.run(["sinfo", "-h"], capture_output=True, check=False).returncode != 0:
        pytest.skip("SLURM is not running (slurm/setup_local_cluster.sh starts it)")
    (tmp_path / "overrides.yaml").write_text(overrides(tmp_path))
    log = tmp_path / "job.out"
    submit = [
        "sbatch", "--parsable", f"--chdir={REPO}", f"--output={log}", "--time=00:20:00",
        str(REPO / "slurm" / "train_cpu.sbatch"), str(REPO / "configs" / "ma2t_uniad_mini.yaml"),
        f"--config={tmp_path / 'overrides.yaml'}",
        "--model.adversary.steps=1",
        f"--data.dataroot={small_dataroot}", "--data.version=v1.0-mini",
        "--data.val_scenes=1", "--data.batch_size=1", "--data.num_workers=0",
        f"--data.cache_dir={tmp_path / 'cache'}",
        f"--trainer.max_steps={MAX_STEPS}", f"--trainer.default_root_dir={tmp_path}",
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    job = subprocess.run(submit, capture_output=True, text=True, check=True, env=env)
    job_id = job.stdout.strip().split(";")[0]
    progress = tmp_path / "progress"
    try:
        wait_for(
            lambda: progress.exists() and int(progress.read_text() or 0) >= SIGNAL_AT_STEP,
            300, f"step {SIGNAL_AT_STEP}", log,
        )  # fmt: skip
        subprocess.run(["scancel", "-s", "USR1", job_id], check=True)
        hpc = tmp_path / "hpc_ckpt_1.ckpt"
        wait_for(lambda: squeue_state(job_id) == "PENDING", 120, "the requeue", log)
        assert hpc.is_file(), "SIGUSR1 left no hpc_ckpt_1.ckpt"
        subprocess.run(["scontrol", "update", f"jobid={job_id}", "StartTime=now"], check=True)
        wait_for(lambda: squeue_state(job_id) == "", 480, "the requeued job to finish", log)
    finally:
        if squeue_state(job_id):
            subprocess.run(["scancel", job_id], check=False)

    output = log.read_text()
    ckpt = torch.load(hpc, weights_only=True)
    saved_step = ckpt["global_step"]
    assert SIGNAL_AT_STEP <= saved_step < MAX_STEPS
    for rank in (0, 1):
        first = json.loads((tmp_path / f"start_0_rank{rank}.json").read_text())
        assert first["global_step"] == 0
        resumed = json.loads((tmp_path / f"start_1_rank{rank}.json").read_text())
        assert resumed["global_step"] == saved_step, output[-3000:]
        assert resumed["dwaa"] == json.loads(json.dumps(ckpt["callbacks"]["DWAA"]))
        end = json.loads((tmp_path / f"end_1_rank{rank}.json").read_text())
        assert end["global_step"] == MAX_STEPS
        assert end["dwaa"]["updates"] == MAX_STEPS // 2 - 1  # updates at steps 4, 6, ..., 24
    assert not (tmp_path / "end_0_rank0.json").exists()  # the first run never finished
    assert "Restoring states from the checkpoint path at" in output and "hpc_ckpt_1" in output
    last = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)
    assert last["global_step"] == MAX_STEPS
