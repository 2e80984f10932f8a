"""A MA2T run resumes from every kind of checkpoint to the uninterrupted run's state, bit for bit.

The run is killed with SIGKILL (no chance to save anything at exit), so only the periodic
``last.ckpt`` of step 3, inside the first epoch of 4 batches, is left. Resuming from it must start
at global step 3 with the checkpoint's DWAA state (a half-filled window) and, on CPU with a fixed
seed, end bit-identical to a run that was never interrupted: the train loader's place in the
epoch is part of the checkpoint (``datamodules.loaders.ResumableLoader``). The PGD random
start of step t is seeded by (seed, t, rank) (``DrivingModule._attack_seed``), so a resumed run
draws the same noise.

The uninterrupted run also writes an end-of-epoch checkpoint (``on_train_epoch_end``, as the
stock configs' ``last.ckpt``) and, from a SIGUSR1 sent to itself in the middle of step 1 with a
handler that saves as Lightning's SLURM handler does, an hpc checkpoint. Resuming from either
(``max_steps`` set, the case Lightning got wrong: ``ma2t_pl.resume``) must give the same
parameters, optimizer and scheduler state, DWAA state and batches as the uninterrupted run.

``test_random_kills_resume_bit_identically`` (slow) kills a run with SIGKILL at several random
moments, resumes from its newest checkpoint each time, and compares the same things.
"""

from __future__ import annotations

import copy
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.trainer.connectors.signal_connector import _HandlersCompose

from callbacks.dwaa import DWAA
from datamodules.loaders import ResumableLoader
from datamodules.samplers import ResumableSampler
from ma2t_pl import resume
from ma2t_pl.cli import main
from tests import tiny_fit

MAX_STEPS = 6
KILL_AFTER_STEP = 3

CALLBACKS = f"""\
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: checkpoints
        monitor: null  # list items merge with the base config's ModelCheckpoint
        filename: "{{step}}"
        save_last: true
        save_top_k: -1
        every_n_train_steps: {KILL_AFTER_STEP}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: checkpoints
        monitor: null
        filename: "epoch-end-{{epoch}}"
        save_top_k: -1  # every epoch end, at on_train_epoch_end (no validation)
    - class_path: callbacks.DWAA
      init_args:
        interval: 2
    - class_path: tests.test_resume.RecordStart
    - class_path: tests.test_resume.RecordBatches
    - class_path: tests.test_resume.RequeueSignalMidStep
    - class_path: tests.test_resume.HangForTheKill
"""
OVERRIDES = tiny_fit.overrides(CALLBACKS)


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


class RecordBatches(pl.Callback):
    """Keeps (global step, epoch, scene, frame) of every batch a fit trains."""

    batches: list[tuple[int, int, list[int], list[int]]] = []

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        RecordBatches.batches = []

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: Any, batch: Any, i: int) -> None:
        RecordBatches.batches.append(
            (trainer.global_step, trainer.current_epoch, batch["scene_index"].tolist(),
             batch["frame_index"].tolist())
        )  # fmt: skip


HPC_SIGNAL_AT_STEP = 1


class RequeueSignalMidStep(pl.Callback):
    """Sends SIGUSR1 to the fit itself between backward and optimizer step of step 1, with a
    handler that saves ``hpc_ckpt_N.ckpt`` as Lightning's SLURM handler does (the fit is not
    under SLURM, so Lightning installs none); ``DrivingModule`` must defer the save to the end
    of the step."""

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        def save_hpc(signum: int, frame: Any) -> None:
            connector = trainer._checkpoint_connector
            trainer.save_checkpoint(connector.hpc_save_path(trainer.default_root_dir))

        self.previous = signal.getsignal(signal.SIGUSR1)
        signal.signal(signal.SIGUSR1, _HandlersCompose([save_hpc]))

    def on_before_optimizer_step(self, trainer: pl.Trainer, *args: Any) -> None:
        if trainer.global_step == HPC_SIGNAL_AT_STEP:
            os.kill(os.getpid(), signal.SIGUSR1)

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        signal.signal(signal.SIGUSR1, self.previous)


def fit_args(root: Path, run: Path) -> list[str]:
    (run / "overrides.yaml").write_text(OVERRIDES)
    return tiny_fit.fit_args("ma2t", root, run, MAX_STEPS)  # 4 train samples: 4 batches an epoch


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


def training_state(cli: Any) -> dict[str, Any]:
    """Everything a fit ends with that its continuation depends on, copied."""
    trainer = cli.trainer
    return {
        "step": trainer.global_step,
        "weights": model_weights(cli),
        "optimizer": copy.deepcopy(trainer.optimizers[0].state_dict()),
        "scheduler": copy.deepcopy(trainer.lr_scheduler_configs[0].scheduler.state_dict()),
        "dwaa": next(c for c in trainer.callbacks if isinstance(c, DWAA)).state_dict(),
        "loss_weights": dict(cli.model.loss_weights),
        "batches": list(RecordBatches.batches),
    }


def end_state(trainer: pl.Trainer, pl_module: Any) -> dict[str, Any]:
    """What a fit run in a subprocess ends with that its continuation depends on, to save."""
    return {
        "step": trainer.global_step,
        "weights": pl_module.model.state_dict(),
        "optimizer": trainer.optimizers[0].state_dict(),
        "scheduler": trainer.lr_scheduler_configs[0].scheduler.state_dict(),
        "dwaa": next(c for c in trainer.callbacks if isinstance(c, DWAA)).state_dict(),
        "loss_weights": dict(pl_module.loss_weights),
    }


def differences(a: Any, b: Any, where: str = "") -> list[str]:
    """Where two nested states differ (tensors compared bit for bit, dtype and shape included)."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        same = (
            isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)
            and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
        )  # fmt: skip
        return [] if same else [where]
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{where} keys"]
        return [d for k in a for d in differences(a[k], b[k], f"{where}/{k}")]
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b):
            return [f"{where} length"]
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in differences(x, y, f"{where}[{i}]")
        ]
    return [] if a == b else [where]


def assert_continues(whole: dict[str, Any], resumed: dict[str, Any], from_step: int) -> None:
    """``resumed`` (a fit resumed at ``from_step``) ends in ``whole``'s state, having trained
    the batches ``whole`` trained from that step on, with the same epoch numbers."""
    expected = [b for b in whole["batches"] if b[0] >= from_step]
    assert resumed["batches"] == expected, "another sample order than the uninterrupted run"
    state = {k: v for k, v in resumed.items() if k != "batches"}
    reference = {k: v for k, v in whole.items() if k != "batches"}
    differ = differences(reference, state)
    assert not differ, f"state differs from the uninterrupted run at {differ[:8]}"


@pytest.fixture(scope="module")
def runs(small_dataroot: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    base = tmp_path_factory.mktemp("resume")
    whole, killed = base / "whole", base / "killed"
    whole.mkdir()
    killed.mkdir()
    cli = in_dir(whole, fit_args(small_dataroot, whole))
    out: dict[str, Any] = {
        "whole_state": training_state(cli),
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


def resume_in_new_dir(root: Path, run: Path, ckpt: Path, ckpt_arg: str | None = None) -> Any:
    """Resume from (a copy of) ``ckpt`` in a fresh run folder, in this process."""
    run.mkdir()
    copy_of = run / ckpt.name
    shutil.copy(ckpt, copy_of)
    return in_dir(run, [*fit_args(root, run), f"--ckpt_path={ckpt_arg or copy_of}"])


@pytest.fixture(scope="module")
def epoch_end_resume(runs: dict[str, Any], small_dataroot: Path) -> dict[str, Any]:
    ckpt = runs["whole_dir"] / "checkpoints" / "epoch-end-epoch=0.ckpt"
    saved = torch.load(ckpt, weights_only=True)
    cli = resume_in_new_dir(small_dataroot, runs["whole_dir"].parent / "from_epoch_end", ckpt)
    return {"saved": saved, "state": training_state(cli), "started": dict(RecordStart.started)}


@pytest.fixture(scope="module")
def hpc_resume(runs: dict[str, Any], small_dataroot: Path) -> dict[str, Any]:
    ckpt = runs["whole_dir"] / "hpc_ckpt_1.ckpt"
    assert ckpt.is_file(), "the SIGUSR1 handler left no hpc checkpoint"
    saved = torch.load(ckpt, weights_only=True)
    cli = resume_in_new_dir(small_dataroot, runs["whole_dir"].parent / "from_hpc", ckpt, "hpc")
    return {"saved": saved, "state": training_state(cli), "started": dict(RecordStart.started)}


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


def test_the_mid_epoch_resume_continues_the_uninterrupted_run(runs):
    whole = runs["whole_state"]
    assert_continues(whole, training_state(runs["resumed"]), KILL_AFTER_STEP)


def test_end_of_epoch_checkpoint_resumes_bit_identically(epoch_end_resume, runs):
    saved = epoch_end_resume["saved"]
    # written at on_train_epoch_end of epoch 0: processed, not yet completed
    assert saved["global_step"] == 4
    progress = saved["loops"]["fit_loop"]["epoch_progress"]["current"]
    assert (progress["processed"], progress["completed"]) == (1, 0)
    assert saved["NuScenesDataModule"] == {"train_loader": {"epoch": 0, "batches_done": 4}}
    assert epoch_end_resume["started"]["step"] == 4
    assert epoch_end_resume["started"]["dwaa"] == saved["callbacks"]["DWAA"]
    whole = runs["whole_state"]
    resumed = epoch_end_resume["state"]
    # epoch 1 on its own shuffle (seed + 1), its batch indices from 0, as in the whole run
    assert [b[1] for b in resumed["batches"]] == [1, 1]
    assert_continues(whole, resumed, 4)


def test_hpc_checkpoint_is_deferred_to_the_step_end_and_resumes_bit_identically(hpc_resume, runs):
    saved = hpc_resume["saved"]
    # the signal came inside step 1 (global step 1); the save waited for the step's end
    assert saved["global_step"] == HPC_SIGNAL_AT_STEP + 1
    assert saved["NuScenesDataModule"]["train_loader"] == {"epoch": 0, "batches_done": 2}
    assert hpc_resume["started"]["step"] == HPC_SIGNAL_AT_STEP + 1
    assert_continues(runs["whole_state"], hpc_resume["state"], HPC_SIGNAL_AT_STEP + 1)


def test_normalise_leaves_other_checkpoints_alone(runs):
    step_ckpt = torch.load(runs["whole_dir"] / "checkpoints" / "step=3.ckpt", weights_only=True)
    before = copy.deepcopy(step_ckpt)
    assert not resume.normalise(step_ckpt)
    assert not differences(before, step_ckpt)
    end = torch.load(
        runs["whole_dir"] / "checkpoints" / "epoch-end-epoch=0.ckpt", weights_only=True
    )
    changed = copy.deepcopy(end)
    assert resume.normalise(changed)
    fit = changed["loops"]["fit_loop"]
    assert fit["epoch_progress"]["current"] == {
        "ready": 1, "started": 1, "processed": 1, "completed": 1
    }  # fmt: skip
    assert fit["epoch_loop.batch_progress"]["current"]["ready"] == 0
    assert (
        fit["epoch_loop.batch_progress"]["total"]
        == end["loops"]["fit_loop"]["epoch_loop.batch_progress"]["total"]
    )
    assert not differences(
        {k: v for k, v in end.items() if k != "loops"},
        {k: v for k, v in changed.items() if k != "loops"},
    )
    assert not resume.normalise(changed)  # applying it twice changes nothing more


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


# ------------------------------------------------------------------- random SIGKILLs (slow)
KILL_MAX_STEPS = 14  # 3.5 epochs of 4 batches
KILLS = 3
KILL_OVERRIDES = """
trainer:
  logger: false
  enable_progress_bar: false
  enable_model_summary: false
  num_sanity_val_steps: 0
  limit_val_batches: 1
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # the stock last.ckpt
      init_args: {{dirpath: checkpoints, monitor: null, save_top_k: 1, filename: last,
                  enable_version_counter: false}}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # mid-epoch ones, also last.ckpt
      init_args: {{dirpath: checkpoints, monitor: null, save_last: true, every_n_train_steps: 3,
                  filename: "step{{step}}"}}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint  # best, at validation end
      init_args: {{dirpath: checkpoints, monitor: val/plan_l2_at_avg, filename: "best{{step}}"}}
    - class_path: callbacks.DWAA
      init_args: {{interval: 2}}
    - class_path: tests.test_resume.KillTestRecorder
      init_args: {{out: {out}}}
model:
  init_checkpoint: null
  warmup_steps: 1
  model:
    class_path: ma2t_pl.models.UniADMini
    init_args: {{dim: 8, bev_size: [8, 8], num_queries: 8, num_map_queries: 4, modes: 2}}
"""


class KillTestRecorder(pl.Callback):
    """For the kill test's subprocesses: one JSON line per batch a fit starts (written at once,
    so a SIGKILL loses none), and the whole training state at the end of a completed fit."""

    def __init__(self, out: str) -> None:
        self.out = Path(out)

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: Any, batch: Any, i: int) -> None:
        record = [trainer.global_step, trainer.current_epoch, batch["frame_index"].tolist()]
        with open(self.out / "batches.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")

    def on_train_end(self, trainer: pl.Trainer, pl_module: Any) -> None:
        torch.save(end_state(trainer, pl_module), self.out / "final.pt")


def start_fit(root: Path, run: Path, resume_from_last: bool) -> subprocess.Popen:
    (run / "overrides.yaml").write_text(KILL_OVERRIDES.format(out=run))
    args = tiny_fit.fit_args("ma2t", root, run, KILL_MAX_STEPS)
    if resume_from_last:
        args.append("--ckpt_path=last")
    repo = Path(__file__).resolve().parents[1]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(repo), os.environ.get("PYTHONPATH", "")]),
    }
    code = "import sys; from ma2t_pl.cli import main; main(sys.argv[1:])"
    with open(run / "fit.log", "a") as log:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(
            [sys.executable, "-c", code, *args], cwd=run, env=env, stdout=log, stderr=log
        )


def batch_records(run: Path) -> list[list[Any]]:
    path = run / "batches.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.mark.slow
def test_random_kills_resume_bit_identically(small_dataroot: Path, tmp_path: Path):
    seed = int(os.environ.get("MA2T_KILL_SEED", time.time_ns() % 100_000))
    rng = random.Random(seed)
    kill_at = [rng.randint(1, 4)]  # at least a checkpoint period (3 steps) apart
    while len(kill_at) < KILLS:
        kill_at.append(kill_at[-1] + rng.randint(3, 4))
    note = f"(MA2T_KILL_SEED={seed}, kills after steps {kill_at})"

    whole, killed = tmp_path / "whole", tmp_path / "killed"
    whole.mkdir()
    killed.mkdir()
    assert start_fit(small_dataroot, whole, False).wait(timeout=600) == 0, note
    reference = batch_records(whole)
    assert [r[0] for r in reference] == list(range(KILL_MAX_STEPS)), note

    kills = []
    for target in kill_at:
        last = killed / "checkpoints" / "last.ckpt"
        earlier = len(batch_records(killed))  # the batches of the segments before this one
        proc = start_fit(small_dataroot, killed, last.exists())
        deadline = time.monotonic() + 300
        while proc.poll() is None and time.monotonic() < deadline:
            if any(r[0] >= target for r in batch_records(killed)[earlier:]):
                time.sleep(rng.uniform(0.0, 1.0))  # anywhere in that step, or the next
                break
            time.sleep(0.05)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
            saved = torch.load(last, weights_only=True) if last.exists() else None
            kind = "epoch end" if saved and resume.saved_at_epoch_end(saved) else "mid-epoch"
            kills.append(f"step {saved['global_step']} ({kind})" if saved else "no checkpoint")
    assert start_fit(small_dataroot, killed, True).wait(timeout=600) == 0, note
    assert len(kills) == KILLS, f"a run ended before its kill {note}"

    by_step = {r[0]: r for r in reference}
    records = batch_records(killed)
    wrong = [r for r in records if by_step.get(r[0]) != r]
    assert not wrong, f"batches other than the uninterrupted run's: {wrong[:4]} {note}"
    assert {r[0] for r in records} == set(by_step), note
    differ = differences(
        torch.load(whole / "final.pt", weights_only=True),
        torch.load(killed / "final.pt", weights_only=True),
    )
    assert not differ, f"the killed and resumed run ends elsewhere: {differ[:8]} {note}"
    print(f"resumed from {kills} {note}: bit-identical")
