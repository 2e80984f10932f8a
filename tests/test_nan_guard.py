"""A non-finite training loss skips the step: a warning, a counter, nothing else changes.

A two-module toy ``EndToEndModel`` returns a NaN or Inf loss for one module during one chosen
global step (every forward of that step, attack forwards included). The step must leave the
parameters exactly as they were, count one skipped step and one skipped DWAA batch, and keep
parameters and DWAA weights finite, in vanilla and adversarial training alike.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader

from callbacks.dwaa import DWAA
from ma2t_pl.adversary import AdversaryConfig
from ma2t_pl.injection import EndToEndModel, InjectionPoint, ModelOutput
from ma2t_pl.lightning_module import DrivingModule

POISONED_STEP = 2
MAX_STEPS = 5


class ToyModel(EndToEndModel):
    """Image -> features -> two heads; ``poison`` (NaN or Inf) multiplies the ``b`` loss."""

    injection_points = (
        InjectionPoint("img", "input pixels", feeds="a", kind="image", value_range=(0.0, 1.0)),
        InjectionPoint("feat", "features to head b", feeds="b"),
    )
    module_names = ("a", "b")
    metric_tasks = ()

    def __init__(self) -> None:
        super().__init__()
        self.encoder = nn.Linear(12, 4)
        self.head_a = nn.Linear(4, 1)
        self.head_b = nn.Linear(4, 1)
        self.poison: float | None = None

    def run(self, batch: Mapping[str, Any]) -> ModelOutput:
        x = self.inject("img", batch["img"]).flatten(1)
        feat = self.inject("feat", torch.relu(self.encoder(x)))
        loss_a = (self.head_a(feat).squeeze(1) - batch["y"]).pow(2).mean()
        loss_b = (self.head_b(feat).squeeze(1) + batch["y"]).abs().mean()
        if self.poison is not None:
            loss_b = loss_b * self.poison
        return ModelOutput(outputs={}, losses={"a": loss_a, "b": loss_b})


class PoisonOneStep(pl.Callback):
    """Poisons every forward of global step ``POISONED_STEP``; keeps the parameters around it."""

    def __init__(self, value: float) -> None:
        self.value = value
        self.before: list[torch.Tensor] = []
        self.after: list[torch.Tensor] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        poisoned = trainer.global_step == POISONED_STEP
        pl_module.model.poison = self.value if poisoned else None
        if poisoned:
            self.before = [p.detach().clone() for p in pl_module.parameters()]

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if pl_module.model.poison is not None:
            self.after = [p.detach().clone() for p in pl_module.parameters()]


def loader() -> DataLoader:
    g = torch.Generator().manual_seed(0)
    samples = [
        {"img": torch.rand(3, 2, 2, generator=g), "y": torch.randn((), generator=g)}
        for _ in range(8)
    ]
    return DataLoader(samples, batch_size=2)


def run(poison: float, adversarial: bool) -> tuple[DrivingModule, DWAA, PoisonOneStep, list]:
    torch.manual_seed(0)
    adversary = None
    if adversarial:
        points = {"img": {"norm": "linf", "eps": 0.05}, "feat": {"norm": "l2", "eps": 0.1}}
        adversary = AdversaryConfig(points=points, steps=2)
    module = DrivingModule(ToyModel(), adversary=adversary, lr=0.05, warmup_steps=0)
    dwaa, poisoner = DWAA(interval=1), PoisonOneStep(poison)
    trainer = pl.Trainer(
        accelerator="cpu", max_steps=MAX_STEPS, logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, inference_mode=False,
        gradient_clip_val=5.0, callbacks=[dwaa, poisoner],
    )  # fmt: skip
    with pytest.warns(RuntimeWarning) as caught:
        trainer.fit(module, train_dataloaders=loader())
    guard = [w for w in caught if "non-finite training loss" in str(w.message)]
    return module, dwaa, poisoner, guard


@pytest.mark.parametrize("poison", [math.nan, math.inf])
@pytest.mark.parametrize("adversarial", [False, True])
def test_a_non_finite_loss_skips_exactly_that_step(poison: float, adversarial: bool):
    module, dwaa, poisoner, guard = run(poison, adversarial)

    assert len(guard) == 1
    message = str(guard[0].message)
    assert f"at global step {POISONED_STEP}" in message and "1 skipped so far" in message
    assert module.skipped_steps == 1
    # The skipped step still counts as a global step: Lightning calls optimizer.step with a
    # closure that returned None, so no parameter has a gradient and AdamW leaves them all alone.
    assert module.trainer.global_step == MAX_STEPS

    assert poisoner.before and poisoner.after
    for before, after in zip(poisoner.before, poisoner.after, strict=True):
        assert torch.equal(before, after)  # no optimizer update, no weight decay, on that step
    assert all(torch.isfinite(p).all() for p in module.parameters())

    assert dwaa.skipped_batches == 1
    assert dwaa.nonfinite == {"a": 0, "b": 0}  # a skipped step's losses never reach DWAA
    # Interval 1: an update at every step from step 2 on. The window that closes on the skipped
    # step has no finite loss, so its ratios fall back to 1 (DWAA's guard), never to NaN.
    assert dwaa.updates == MAX_STEPS - 1
    assert all(math.isfinite(v) for h in dwaa.history for v in h.values())
    assert all(math.isfinite(w) for w in dwaa.weights.values())
    assert module.loss_weights == dwaa.weights
    assert all(math.isfinite(v) for v in dwaa.sums.values())
