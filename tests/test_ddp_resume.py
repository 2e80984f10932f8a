"""Two-process DDP (gloo, CPU): a dying rank stops the other, and the run resumes bit for bit.

One MA2T fit (tiny UniAD-mini, DWAA interval 4, ``last.ckpt`` every 3 steps, 2 batches per
epoch and rank) is cut twice:

1. launched by Lightning (rank 0 starts rank 1); rank 1 is SIGKILLed while it waits before
   step 4, so rank 0 is alone in the step's gradient all-reduce: it must exit non-zero within
   ``SURVIVOR_EXIT_S``. ``last.ckpt`` of step 3 (mid-epoch, mid DWAA window) is what is kept.
2. resumed from it with both ranks started as SLURM's ``srun`` or ``torchrun`` start them (each
   its own process, ``LOCAL_RANK`` set, no Lightning launcher watching); rank 0 is SIGKILLed
   before step 7, and rank 1 must exit non-zero in time. ``last.ckpt`` of step 6 is kept.
3. resumed from that to the end.

Both ranks must end with the parameters, optimizer and scheduler state and DWAA state (open
window included) of an uninterrupted two-process run, having trained the same batches.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import pytest
import torch

from tests import tiny_fit
from tests.test_resume import differences, end_state

REPO = Path(__file__).resolve().parents[1]
MAX_STEPS = 10
SAVE_EVERY = 3
SURVIVOR_EXIT_S = 60.0  # gloo reports the dead peer at once; its collective timeout is 30 min
HANG_ENV = "MA2T_TEST_HANG"  # "rank:step": that rank waits for its SIGKILL before that step
DDP_ENV = ("MASTER_ADDR", "MASTER_PORT", "WORLD_SIZE", "NODE_RANK", "LOCAL_RANK", "GROUP_RANK")


def overrides(out: Path) -> str:
    return tiny_fit.overrides(
        "    - class_path: lightning.pytorch.callbacks.ModelCheckpoint\n"
        "      init_args: {dirpath: checkpoints, monitor: null, save_top_k: 0, save_last: true,\n"
        f"                  every_n_train_steps: {SAVE_EVERY}}}\n"
        "    - class_path: callbacks.DWAA\n"
        "      init_args: {interval: 4}\n"
        "    - class_path: tests.test_ddp_resume.RankRecorder\n"
        f"      init_args: {{out: {out}}}\n"
    )


class RankRecorder(pl.Callback):
    """Per rank: its pid, one JSON line per batch it starts (written at once, so a SIGKILL loses
    none) and, at the end of a completed fit, its whole training state. Hangs where
    ``HANG_ENV`` says."""

    def __init__(self, out: str) -> None:
        self.out = Path(out)

    def on_train_start(self, trainer: pl.Trainer, pl_module: Any) -> None:
        (self.out / f"pid_rank{trainer.global_rank}").write_text(str(os.getpid()))

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: Any, batch: Any, i: int) -> None:
        rank = trainer.global_rank
        record = [trainer.global_step, trainer.current_epoch, batch["frame_index"].tolist()]
        with open(self.out / f"batches_rank{rank}.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        if os.environ.get(HANG_ENV) == f"{rank}:{trainer.global_step}":
            time.sleep(3600)

    def on_train_end(self, trainer: pl.Trainer, pl_module: Any) -> None:
        torch.save(end_state(trainer, pl_module), self.out / f"final_rank{trainer.global_rank}.pt")


def fit_command(root: Path, run: Path, resume: bool) -> list[str]:
    (run / "overrides.yaml").write_text(overrides(run))
    args = [
        sys.executable, "-m", "ma2t_pl", *tiny_fit.fit_args("ma2t", root, run, MAX_STEPS),
        "--trainer.accelerator=cpu", "--trainer.strategy=ddp", "--trainer.devices=2",
    ]  # fmt: skip
    return [*args, "--ckpt_path=last"] if resume else args


def base_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in DDP_ENV}
    return {**env, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", **extra}


def lightning_launched(root: Path, run: Path, resume: bool, **env: str) -> subprocess.Popen:
    """Rank 0, which starts rank 1 itself (Lightning's local launcher)."""
    with open(run / "fit.log", "a") as log:
        return subprocess.Popen(
            fit_command(root, run, resume), cwd=run, env=base_env(**env), stdout=log, stderr=log
        )


def externally_launched(root: Path, run: Path, resume: bool, **env: str) -> list[subprocess.Popen]:
    """Both ranks, each started here with the variables ``srun`` / ``torchrun`` set."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = []
    for rank in (0, 1):
        ddp = {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "WORLD_SIZE": "2",
               "NODE_RANK": "0", "LOCAL_RANK": str(rank)}  # fmt: skip
        with open(run / f"fit_rank{rank}.log", "a") as log:
            procs.append(
                subprocess.Popen(
                    fit_command(root, run, resume),
                    cwd=run,
                    env=base_env(**ddp, **env),
                    stdout=log,
                    stderr=log,
                )  # fmt: skip
            )
    return procs


def records(run: Path, rank: int) -> list[list[Any]]:
    path = run / f"batches_rank{rank}.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def wait_until_hanging(run: Path, rank: int, step: int, procs: list[subprocess.Popen]) -> None:
    deadline = time.monotonic() + 600
    while not any(r[0] == step for r in records(run, rank)[-1:]):
        assert all(p.poll() is None for p in procs), "a rank ended before the kill"
        assert time.monotonic() < deadline, f"rank {rank} never reached step {step}"
        time.sleep(0.1)
    time.sleep(1.0)  # the other rank is now inside the step, waiting for this one


def kill_and_time_the_survivor(victim_pid: int, survivor: subprocess.Popen) -> float:
    killed_at = time.monotonic()
    os.kill(victim_pid, signal.SIGKILL)
    try:
        code = survivor.wait(timeout=SURVIVOR_EXIT_S)
    except subprocess.TimeoutExpired:
        survivor.kill()
        survivor.wait()
        pytest.fail(f"the surviving rank still ran {SURVIVOR_EXIT_S} s after its peer died")
    assert code != 0, "the surviving rank exited 0 although its peer died mid-step"
    return time.monotonic() - killed_at


def reap(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()


def final_state(run: Path, rank: int) -> dict[str, Any]:
    return torch.load(run / f"final_rank{rank}.pt", weights_only=True)


@pytest.fixture(scope="module")
def runs(small_dataroot: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    base = tmp_path_factory.mktemp("ddp_resume")
    whole, cut = base / "whole", base / "cut"
    whole.mkdir()
    cut.mkdir()
    assert lightning_launched(small_dataroot, whole, False).wait(timeout=600) == 0
    out: dict[str, Any] = {"whole": whole, "cut": cut, "kept": [], "survivor_s": []}
    last = cut / "checkpoints" / "last.ckpt"

    # 1. Lightning's launcher; rank 1 dies before step 4
    rank0 = lightning_launched(small_dataroot, cut, False, **{HANG_ENV: "1:3"})
    try:
        wait_until_hanging(cut, 1, 3, [rank0])
        rank1 = int((cut / "pid_rank1").read_text())
        out["survivor_s"].append(kill_and_time_the_survivor(rank1, rank0))
    finally:
        reap([rank0])
    out["kept"].append(
        (sorted(p.name for p in last.parent.iterdir()), torch.load(last, weights_only=True))
    )

    # 2. ranks started as srun starts them; rank 0 dies before step 7
    procs = externally_launched(small_dataroot, cut, True, **{HANG_ENV: "0:6"})
    try:
        wait_until_hanging(cut, 0, 6, procs)
        out["survivor_s"].append(kill_and_time_the_survivor(procs[0].pid, procs[1]))
    finally:
        reap(procs)
    out["kept"].append(
        (sorted(p.name for p in last.parent.iterdir()), torch.load(last, weights_only=True))
    )

    # 3. to the end
    assert lightning_launched(small_dataroot, cut, True).wait(timeout=600) == 0
    print(f"surviving rank exited {[round(s, 1) for s in out['survivor_s']]} s after the kill")
    return out


@pytest.mark.slow
def test_a_dead_rank_stops_the_other_and_the_last_checkpoint_is_kept(runs):
    assert all(s < SURVIVOR_EXIT_S for s in runs["survivor_s"])
    (names1, ckpt1), (names2, ckpt2) = runs["kept"]
    assert names1 == names2 == ["last.ckpt"]  # no partial file beside it
    assert ckpt1["global_step"] == SAVE_EVERY and ckpt2["global_step"] == 2 * SAVE_EVERY
    window = ckpt1["callbacks"]["DWAA"]
    assert window["last_step"] == 0 and all(n == 2 * 3 for n in window["counts"].values())


@pytest.mark.slow
@pytest.mark.parametrize("rank", [0, 1])
def test_the_cut_run_ends_where_the_uninterrupted_run_ends(runs, rank: int):
    reference = {r[0]: r for r in records(runs["whole"], rank)}
    assert sorted(reference) == list(range(MAX_STEPS))
    trained = records(runs["cut"], rank)
    wrong = [r for r in trained if reference.get(r[0]) != r]
    assert not wrong, f"rank {rank} trained other batches: {wrong[:4]}"
    assert {r[0] for r in trained} == set(reference)
    whole, cut = final_state(runs["whole"], rank), final_state(runs["cut"], rank)
    assert cut["step"] == MAX_STEPS and cut["dwaa"]["updates"] == 1  # at step 8
    differ = differences(whole, cut)
    assert not differ, f"rank {rank} ends elsewhere: {differ[:8]}"


@pytest.mark.slow
def test_both_ranks_hold_the_same_dwaa_state_open_window_included(runs):
    ranks = [final_state(runs["cut"], r)["dwaa"] for r in (0, 1)]
    assert ranks[0] == ranks[1]
    assert all(n == 2 * 2 for n in ranks[0]["counts"].values())  # steps 9, 10 of both ranks
