"""The schedules through ``ma2t fit``: free replays every batch m times, one forward and one
backward per replay, and resumes between two replays exactly; warm start resumes with its noise.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import pytest
import torch

from ma2t_pl.cli import main
from tests import tiny_fit
from tests.test_resume import differences

REPLAYS = 3


class Replays(pl.Callback):
    """Per optimizer step: the batch's samples, the LR, and the forward and backward counts;
    stops the fit after step ``stop_at`` (the schedule still planned for ``max_steps``)."""

    steps: list[dict[str, Any]] = []
    stop_at: int | None = None

    def on_train_start(self, trainer: pl.Trainer, pl_module: Any) -> None:
        Replays.steps = []
        self.forwards = self.backwards = 0
        self.before: torch.Tensor | None = None

        def forward(*args: Any) -> None:
            self.forwards += 1

        def backward(grad: torch.Tensor) -> None:
            self.backwards += 1

        pl_module.model.register_forward_hook(forward)
        next(pl_module.model.parameters()).register_hook(backward)

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: Any, batch: Any, i: int) -> None:
        self.forwards = self.backwards = 0
        self.before = _params(pl_module)
        self.tokens = list(batch["sample_token"])

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: Any, *args: Any) -> None:
        Replays.steps.append(
            {
                "step": trainer.global_step,
                "tokens": self.tokens,
                "forwards": self.forwards,
                "backwards": self.backwards,
                "moved": not torch.equal(self.before, _params(pl_module)),
                "lr": trainer.optimizers[0].param_groups[0]["lr"],
            }
        )
        if trainer.global_step == Replays.stop_at:
            trainer.should_stop = True


def _params(pl_module: Any) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in pl_module.model.parameters()])


def callbacks(run: Path) -> str:
    """last.ckpt at step 4 into ``run / 'checkpoints'``, DWAA and the recorder."""
    return (
        "    - class_path: lightning.pytorch.callbacks.ModelCheckpoint\n"
        f"      init_args: {{dirpath: {run / 'checkpoints'}, monitor: null, save_top_k: 0,\n"
        "                  save_last: true, every_n_train_steps: 4}\n"
        "    - class_path: callbacks.DWAA\n"
        "      init_args: {interval: 2}\n"
        "    - class_path: tests.test_schedules_fit.Replays\n"
    )


def fit(root: Path, run: Path, max_steps: int, *extra: str, stop_at: int | None = None) -> Any:
    Replays.stop_at = stop_at
    run.mkdir(parents=True, exist_ok=True)
    (run / "overrides.yaml").write_text(tiny_fit.overrides(callbacks(run)))
    return main([*tiny_fit.fit_args("ma2t", root, run, max_steps), *extra])


FREE = ("--model.adversary.schedule=free", f"--model.adversary.replays={REPLAYS}")


def state(cli: Any) -> dict[str, Any]:
    module = cli.model
    return {
        "weights": module.model.state_dict(),
        "optimizer": cli.trainer.optimizers[0].state_dict(),
        "loss_weights": dict(module.loss_weights),
        "free": module.free.state_dict() if module.free else None,
        "warm": module.warm_start.state_dict() if module.warm_start else None,
    }


def test_free_updates_the_weights_m_times_per_batch_at_one_forward_and_backward_each(
    small_dataroot: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    monkeypatch.chdir(tmp_path)
    cli = fit(small_dataroot, tmp_path / "run", 2 * REPLAYS, *FREE)
    steps = Replays.steps
    assert [s["step"] for s in steps] == list(range(1, 2 * REPLAYS + 1))
    # each batch trained m times in a row, then another batch
    assert all(steps[i]["tokens"] == steps[0]["tokens"] for i in range(REPLAYS))
    assert steps[REPLAYS]["tokens"] != steps[0]["tokens"]
    assert all(s["tokens"] == steps[REPLAYS]["tokens"] for s in steps[REPLAYS:])
    for s in steps:  # every replay: one forward, one backward, one weight update
        assert (s["forwards"], s["backwards"], s["moved"]) == (1, 1, True), s
    assert len({s["lr"] for s in steps}) == len(steps)  # the schedule steps per replay
    assert cli.trainer.num_training_batches == 4 * REPLAYS  # 4 train samples of batch 1
    free = cli.model.free
    assert free.steps == 2 * REPLAYS and set(free.carried) == set(cli.model.adversary.points)
    for name, delta in free.carried.items():
        eps = cli.model.adversary.points[name].eps
        assert delta.abs().max() <= eps * (1 + 1e-6) and delta.abs().max() > 0, name


def test_free_resumes_between_two_replays_as_if_never_stopped(
    small_dataroot: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    monkeypatch.chdir(tmp_path)
    whole = state(fit(small_dataroot, tmp_path / "whole", 6, *FREE))
    whole_steps = list(Replays.steps)
    fit(small_dataroot, tmp_path / "cut", 6, *FREE, stop_at=4)  # the first replay of batch 2
    ckpt = tmp_path / "cut" / "checkpoints" / "last.ckpt"
    resumed_cli = fit(small_dataroot, tmp_path / "cut", 6, *FREE, f"--ckpt_path={ckpt}")
    assert [s["tokens"] for s in Replays.steps] == [s["tokens"] for s in whole_steps[4:]]
    assert differences(whole, state(resumed_cli)) == []


def test_warm_start_resumes_with_the_same_noise(
    small_dataroot: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    monkeypatch.chdir(tmp_path)
    warm = ("--model.adversary.schedule=warm_start",)
    whole = state(fit(small_dataroot, tmp_path / "whole", 6, *warm))
    assert len(whole["warm"]["entries"]) == 4  # 4 train samples, all visited
    fit(small_dataroot, tmp_path / "cut", 6, *warm, stop_at=4)
    ckpt = tmp_path / "cut" / "checkpoints" / "last.ckpt"
    assert len(torch.load(ckpt, weights_only=True)["ma2t_warm_start"]["entries"]) == 4
    resumed = state(fit(small_dataroot, tmp_path / "cut", 6, *warm, f"--ckpt_path={ckpt}"))
    assert differences(whole, resumed) == []


def test_fgsm_rs_trains_through_the_cli(
    small_dataroot: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    monkeypatch.chdir(tmp_path)
    cli = fit(small_dataroot, tmp_path / "run", 2, "--model.adversary.schedule=fgsm_rs")
    assert cli.trainer.global_step == 2
    assert cli.model.adversary.schedule == "fgsm_rs" and cli.model.adversary.inner_steps == 1
