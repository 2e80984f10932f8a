"""A MA2T run killed mid-epoch resumes from its last checkpoint to the uninterrupted run's weights.

The run is killed with SIGKILL (no chance to save anything at exit), so only the periodic
``last.ckpt`` of step 3, inside the first epoch of 4 batches, is left. Resuming from it must start
at global step 3 with the checkpoint's DWAA state (a half-filled window) and, on CPU with a fixed
seed, end bit-identical to a run that was never interrupted: the train loader's place in the
epoch is part of the checkpoint (``datamodules.datamodule.ResumableLoader``). The PGD random
start draws from the global RNG, which Lightning does not checkpoint, so this run starts the
attack at zero noise.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import pytest
import torch

from callbacks.dwaa import DWAA
from datamodules.datamodule import ResumableLoader, ResumableSampler
from ma2t_pl.cli import main

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "ma2t_uniad_mini.yaml"
MAX_STEPS = 6
KILL_AFTER_STEP = 3

OVERRIDES = f"""
trainer:
  logger: false
  enable_progress_bar: false
  enable_model_summary: false
  limit_val_batches: 0
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: checkpoints
        monitor: null  # list items merge with the base config's ModelCheckpoint
        filename: "{{step}}"
        save_last: true
        save_top_k: -1
        every_n_train_steps: {KILL_AFTER_STEP}
    - class_path: callbacks.DWAA
      init_args:
        interval: 2
    - class_path: tests.test_resume.RecordStart
    - class_path: tests.test_resume.HangForTheKill
model:
  init_checkpoint: null
  warmup_steps: 1
  model:
    class_path: ma2t_pl.models.UniADMini
    init_args: {{dim: 8, bev_size: [8, 8], num_queries: 8, num_map_queries: 4, modes: 2}}
"""


HANG_ENV = "MA2T_TEST_HANG_AT_STEP"


class HangForTheKill(pl.Callback):
    """In the run to be killed (``HANG_ENV`` set), stop before the batch after the checkpointed
    step and wait for SIGKILL, so the kill lands mid-epoch however fast the machine is."""

    def on_train_batch_start(self, trainer: pl.Trainer, *args: Any) -> None:
        hang_at = os.environ.get(HANG_ENV)
        if hang_at is not None and trainer.global_step == int(hang_at):
            time.sleep(3600)


class RecordStart(pl.Callback):
    """Keeps the global step and DWAA state a fit starts training from (after any restore)."""

    started: dict[str, Any] = {}

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        dwaa = next(c for c in trainer.callbacks if isinstance(c, DWAA))
        RecordStart.started = {"step": trainer.global_step, "dwaa": dwaa.state_dict()}


def fit_args(root: Path, run: Path) -> list[str]:
    (run / "overrides.yaml").write_text(OVERRIDES)
    return [
        "fit",
        f"--config={CONFIG}",
        f"--config={run / 'overrides.yaml'}",
        "--model.adversary.steps=1",
        f"--data.dataroot={root}",
        "--data.version=v1.0-mini",
        "--data.val_scenes=1",
        "--data.batch_size=1",  # 4 train samples: 4 batches per epoch
        "--data.num_workers=0",
        f"--data.cache_dir={run.parent / 'cache'}",
        f"--trainer.max_steps={MAX_STEPS}",
        f"--trainer.default_root_dir={run}",
    ]


def in_dir(folder: Path, args: list[str]) -> Any:
    """``main(args)`` with ``folder`` as working directory (the relative checkpoint dirpath)."""
    old = Path.cwd()
    os.chdir(folder)
    try:
        return main(args)
    finally:
        os.chdir(old)


def kill_after_checkpoint(args: list[str], run: Path, timeout: float = 240.0) -> Path:
    """Start ``ma2t fit`` in a subprocess, SIGKILL it once last.ckpt is complete; return it."""
    last = run / "checkpoints" / "last.ckpt"
    repo = Path(__file__).resolve().parents[1]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(repo), os.environ.get("PYTHONPATH", "")]),
        HANG_ENV: str(KILL_AFTER_STEP),
    }
    code = "import sys; from ma2t_pl.cli import main; main(sys.argv[1:])"
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *args], cwd=run, env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + timeout
        size = -1
        while time.monotonic() < deadline and proc.poll() is None:
            now = last.stat().st_size if last.exists() else -1
            if now > 0 and now == size:  # unchanged for one poll: fully written
                break
            size = now
            time.sleep(0.5)
        assert proc.poll() is None, f"the run ended before it was killed: {proc.stderr.read()}"
        assert last.exists(), "no last.ckpt within the timeout"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    return last


def model_weights(cli: Any) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in cli.model.model.state_dict().items()}


@pytest.fixture(scope="module")
def runs(small_dataroot: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    base = tmp_path_factory.mktemp("resume")
    whole, killed = base / "whole", base / "killed"
    whole.mkdir()
    killed.mkdir()
    cli = in_dir(whole, fit_args(small_dataroot, whole))
    out: dict[str, Any] = {
        "whole_weights": model_weights(cli),
        "whole_dwaa": next(c for c in cli.trainer.callbacks if isinstance(c, DWAA)).state_dict(),
        "whole_dir": whole,
    }
    last = kill_after_checkpoint(fit_args(small_dataroot, killed), killed)
    out["killed_ckpt"] = torch.load(last, weights_only=True)
    cli = in_dir(killed, [*fit_args(small_dataroot, killed), f"--ckpt_path={last}"])
    out["started"] = dict(RecordStart.started)
    out["resumed"] = cli
    out["resumed_weights"] = model_weights(cli)
    out["killed_dir"] = killed
    return out


def test_the_kill_left_a_mid_epoch_checkpoint(runs):
    ckpt = runs["killed_ckpt"]
    assert ckpt["global_step"] == KILL_AFTER_STEP
    assert ckpt["loops"]["fit_loop"]["epoch_progress"]["current"]["completed"] == 0
    position = {"epoch": 0, "batches_done": KILL_AFTER_STEP}
    assert ckpt["NuScenesDataModule"] == {"train_loader": position}
    assert ckpt["loops"]["fit_loop"]["state_dict"]["combined_loader"] == [position]


def test_resume_starts_at_the_saved_step_with_the_saved_dwaa_state(runs):
    saved = runs["killed_ckpt"]["callbacks"]["DWAA"]
    assert runs["started"]["step"] == KILL_AFTER_STEP
    assert runs["started"]["dwaa"] == saved
    # Step 3 of interval 2: one batch in the open window, no update yet (the first is at step 4).
    assert saved["updates"] == 0 and saved["last_step"] == 2
    assert all(n == 1 for n in saved["counts"].values())


def test_resumed_run_ends_where_the_uninterrupted_run_ends(runs):
    cli = runs["resumed"]
    assert cli.trainer.global_step == MAX_STEPS
    dwaa = next(c for c in cli.trainer.callbacks if isinstance(c, DWAA))
    assert dwaa.state_dict() == runs["whole_dwaa"]
    assert dwaa.updates == 2  # steps 4 and 6
    assert cli.model.loss_weights == runs["whole_dwaa"]["weights"]
    whole = runs["whole_weights"]
    resumed = runs["resumed_weights"]
    assert whole.keys() == resumed.keys()
    differ = [k for k in whole if not torch.equal(whole[k], resumed[k])]
    assert not differ, f"weights differ from the uninterrupted run: {differ[:5]}"


def test_every_checkpoint_loads_with_weights_only(runs):
    files = sorted(runs["whole_dir"].glob("checkpoints/*.ckpt"))
    files += sorted(runs["killed_dir"].glob("checkpoints/*.ckpt"))
    names = {f.name for f in files}
    assert {"last.ckpt", "step=3.ckpt", "step=6.ckpt"} <= names
    for f in files:
        ckpt = torch.load(f, weights_only=True)
        assert "DWAA" in ckpt["callbacks"]


def test_train_loader_resumes_mid_epoch_and_after_the_last_batch():
    def loader(epoch: int = 0) -> ResumableLoader:
        sampler = ResumableSampler(list(range(10)), num_replicas=1, rank=0, seed=3)
        sampler.set_epoch(epoch)
        return ResumableLoader(list(range(10)), batch_size=2, sampler=sampler)

    epoch0 = [b.tolist() for b in loader(0)]
    epoch1 = [b.tolist() for b in loader(1)]
    assert sorted(sum(epoch0, [])) == list(range(10)) and epoch0 != epoch1

    resumed = loader()
    resumed.load_state_dict({"epoch": 0, "batches_done": 2})
    assert [b.tolist() for b in resumed] == epoch0[2:]
    assert resumed.state_dict() == {"epoch": 0, "batches_done": 5}

    at_end = loader()
    at_end.load_state_dict({"epoch": 0, "batches_done": 5})  # saved after the last batch
    assert at_end.state_dict() == {"epoch": 1, "batches_done": 0}
    assert [b.tolist() for b in at_end] == epoch1
