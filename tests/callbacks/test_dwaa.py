"""DWAA: the paper's update and the reference code's rule against hand-computed numbers, guards,
checkpoint state, and the cadence by global step inside a real Lightning Trainer."""

from __future__ import annotations

import math

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from lightning.pytorch.loggers import CSVLogger
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

from callbacks.dwaa import DWAA, dwaa_update, paper_alpha, reference_weights, safe_ratio

NAMES = ("a", "b", "c")
# Unweighted module losses of the batches that end at global steps 1..8 (rows), modules a, b, c.
LOSSES = [
    [4.0, 2.0, 1.0],
    [3.0, 2.0, 1.0],
    [2.0, 1.8, 1.1],
    [2.0, 1.6, 0.9],
    [1.0, 1.5, 1.0],
    [1.4, 1.3, 1.0],
    [0.9, 1.2, 0.8],
    [0.7, 1.0, 0.9],
]


def feed(callback: DWAA, rows, first_step: int = 1) -> dict[int, dict[str, float]]:
    """Drive the callback's rule one batch per global step; the weights after each update."""
    updates = {}
    for step, row in enumerate(rows, start=first_step):
        if callback.observe(step, {n: torch.tensor(v) for n, v in zip(NAMES, row, strict=True)}):
            updates[step] = dict(callback.weights)
    return updates


def fresh(**kwargs) -> DWAA:
    callback = DWAA(**kwargs)
    callback.start(NAMES)
    return callback


def test_paper_update_by_hand():
    # R = (0.5, 1, 1.5): mean 1, population std sqrt(1/6), z = (-1.2247, 0, 1.2247),
    # gamma = (0.29384, 1, 3.40328), alpha = 3 gamma / sum = (0.18767, 0.63869, 2.17364),
    # W = 0.2 * 1 + 0.8 * alpha.
    new = dwaa_update(dict.fromkeys(NAMES, 1.0), {"a": 0.5, "b": 1.0, "c": 1.5}, r=0.2)
    assert new == pytest.approx({"a": 0.3501338737, "b": 0.7109502657, "c": 1.9389158607})


def test_paper_sequence_by_hand():
    # Window means (interval 2): (3.5, 2, 1), (2, 1.7, 1), (1.2, 1.4, 1), (0.8, 1.1, 0.85);
    # the first update closes the second window (step 4), using R = means[1] / means[0].
    updates = feed(fresh(interval=2), LOSSES)
    assert list(updates) == [4, 6, 8]
    assert updates[4] == pytest.approx({"a": 0.3413882766, "b": 0.8787955071, "c": 1.7798162163})
    assert updates[6] == pytest.approx({"a": 0.2143003016, "b": 0.7479355835, "c": 2.0377641149})
    assert updates[8] == pytest.approx({"a": 0.1842748191, "b": 0.8275802597, "c": 1.9881449212})


def test_equal_ratios_pull_the_weights_towards_one():
    assert paper_alpha({"a": 0.9, "b": 0.9, "c": 0.9}) == {"a": 1.0, "b": 1.0, "c": 1.0}
    new = dwaa_update({"a": 2.0, "b": 0.5, "c": 0.5}, {"a": 0.9, "b": 0.9, "c": 0.9}, r=0.2)
    assert new == pytest.approx({"a": 1.2, "b": 0.9, "c": 0.9})


def test_bad_losses_never_make_bad_weights():
    callback = fresh(interval=2)
    rows = [
        [math.nan, 1.0, 0.0],
        [math.inf, 1.0, 0.0],  # window 1: a has no finite loss, c is 0
        [2.0, -math.inf, 1.0],
        [2.0, 0.5, 1.0],  # window 2: b = 0.5 from its one finite batch
    ]
    updates = feed(callback, rows)
    # R = (1: a missing, 0.5 / 1, 1: c's denominator is 0): mean 5/6, std sqrt(1/18),
    # z = (1/sqrt 2, -sqrt 2, 1/sqrt 2), gamma = (2.02811, 0.24312, 2.02811),
    # alpha = (1.41518, 0.16964, 1.41518), W = 0.2 + 0.8 alpha.
    assert list(updates) == [4]
    assert updates[4] == pytest.approx({"a": 1.3321431599, "b": 0.3357136802, "c": 1.3321431599})
    assert callback.nonfinite == {"a": 2, "b": 1, "c": 0}
    assert safe_ratio(1.0, 0.0) == safe_ratio(math.nan, 1.0) == safe_ratio(1.0, math.inf) == 1.0


def test_skipped_steps_are_counted_and_left_out():
    callback = fresh(interval=2)
    callback.observe(1, None)
    callback.observe(2, {"a": 1.0, "b": 2.0, "c": 3.0})
    assert callback.skipped_batches == 1
    assert callback.history == [{"a": 1.0, "b": 2.0, "c": 3.0}]


def test_reference_rule_by_hand():
    # softmax((0.5, 1, 1.5) / 100) * 3
    assert reference_weights({"a": 0.5, "b": 1.0, "c": 1.5}) == pytest.approx(
        {"a": 0.9950041875, "b": 0.9999916667, "c": 1.0050041458}
    )
    # softmax((0, 0, 4)) = (0.0177, 0.0177, 0.9646): two entries raised to 0.08, the excess
    # 0.1246 taken from the third (0.84); times 3.
    assert reference_weights({"a": 0.0, "b": 0.0, "c": 400.0}) == pytest.approx(
        {"a": 0.24, "b": 0.24, "c": 2.52}
    )


def test_reference_sequence_uses_single_batches_one_interval_apart():
    # Snapshots at steps 2, 4, 6, 8 are rows 2, 4, 6, 8; the update at step 6 uses rows 4 / 2,
    # the one at step 8 rows 6 / 4 (each before recording its own batch).
    updates = feed(fresh(interval=2, rule="reference"), LOSSES)
    assert list(updates) == [6, 8]
    assert updates[6] == pytest.approx({"a": 0.998778071, "b": 1.0001106615, "c": 1.0011112674})
    assert updates[8] == pytest.approx({"a": 0.9982546529, "b": 0.9993783198, "c": 1.0023670273})


def test_disabled_keeps_weights_at_one():
    callback = fresh(interval=2, enabled=False)
    assert feed(callback, LOSSES) == {}
    assert callback.weights == dict.fromkeys(NAMES, 1.0)


def test_state_round_trip_continues_exactly(tmp_path):
    whole = fresh(interval=2)
    feed(whole, LOSSES)
    first = fresh(interval=2)
    feed(first, LOSSES[:5])  # stops inside a window
    torch.save(first.state_dict(), tmp_path / "dwaa.pt")
    resumed = DWAA(interval=2)
    resumed.load_state_dict(torch.load(tmp_path / "dwaa.pt", weights_only=True))
    resumed.start(NAMES)
    feed(resumed, LOSSES[5:], first_step=6)
    assert resumed.state_dict() == whole.state_dict()
    with pytest.raises(ValueError, match="DWAA.interval"):
        DWAA(interval=3).load_state_dict(first.state_dict())


@pytest.mark.parametrize(
    ("kwargs", "option"),
    [
        ({"interval": 0}, "DWAA.interval"),
        ({"r": 1.5}, "DWAA.r"),
        ({"r": -0.1}, "DWAA.r"),
        ({"rule": "dwa"}, "DWAA.rule"),
    ],
)
def test_bad_options_are_named(kwargs, option):
    with pytest.raises(ValueError, match=option):
        DWAA(**kwargs)


# -- inside a real Trainer -------------------------------------------------------------------


def step_losses(step: int) -> list[float]:
    """The toy module's losses for the batch trained at ``step`` (optimizer steps so far)."""
    return [(j + 1) * 0.9 ** (step * (j + 1) / 3) + 0.05 * (step % 2) for j in range(3)]


class ToyModule(pl.LightningModule):
    """Obeys the DWAA contract: module_names, a plain loss_weights dict, module_losses out."""

    module_names = NAMES

    def __init__(self) -> None:
        super().__init__()
        self.layer = nn.Linear(2, 1)
        self.loss_weights = dict.fromkeys(NAMES, 1.0)
        self.seen: list[tuple[int, dict[str, float]]] = []

    def training_step(self, batch, batch_idx):
        step = self.trainer.global_step
        self.seen.append((step, dict(self.loss_weights)))
        losses = {n: torch.tensor(v) for n, v in zip(NAMES, step_losses(step), strict=True)}
        total = self.layer(batch[0]).pow(2).mean()
        total = total + sum(self.loss_weights[n] * loss for n, loss in losses.items())
        return {"loss": total, "module_losses": losses}

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)

    def train_dataloader(self):
        return DataLoader(TensorDataset(torch.randn(4, 2)), batch_size=1)


def trainer(max_steps: int, callback: DWAA, **kwargs) -> pl.Trainer:
    options = {"logger": False, "enable_checkpointing": False} | kwargs
    return pl.Trainer(
        max_steps=max_steps,
        callbacks=[callback],
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
        **options,
    )


def expected_weights(windows: list[list[int]]) -> dict[str, float]:
    """The paper's rule applied by hand to the window means of the given batches' steps."""
    means = [np.mean([step_losses(s) for s in steps], axis=0) for steps in windows]
    weights = dict.fromkeys(NAMES, 1.0)
    for older, newer in zip(means, means[1:], strict=False):
        weights = dwaa_update(weights, dict(zip(NAMES, newer / older, strict=True)), r=0.2)
    return weights


def test_cadence_follows_global_step_across_epochs(tmp_path):
    module, callback = ToyModule(), DWAA(interval=3)
    trainer(12, callback, logger=CSVLogger(tmp_path, name="", version="")).fit(module)
    # 3 epochs of 4 batches; windows of 3 steps straddle the epoch ends; updates at 6, 9, 12.
    changes = [
        s for (s, w), (_, prev) in zip(module.seen[1:], module.seen, strict=False) if w != prev
    ]
    assert changes == [6, 9]  # the update at step 12 lands after the last batch
    at_9 = dict(module.seen)[9]
    assert at_9 == pytest.approx(expected_weights([[0, 1, 2], [3, 4, 5], [6, 7, 8]]))
    windows = [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11]]
    assert module.loss_weights == pytest.approx(expected_weights(windows))
    logged = (tmp_path / "metrics.csv").read_text().splitlines()
    header = logged[0].split(",")
    rows = [dict(zip(header, line.split(","), strict=True)) for line in logged[1:]]
    logged_weights = [(int(r["step"]), float(r["dwaa/w_a"])) for r in rows if r.get("dwaa/w_a")]
    assert [s for s, _ in logged_weights] == [0, 6, 9, 12]  # the start, then every update
    assert logged_weights[0][1] == 1.0


def test_gradient_accumulation_counts_optimizer_steps():
    module, callback = ToyModule(), DWAA(interval=3)
    trainer(6, callback, accumulate_grad_batches=2).fit(module)
    # 12 batches, two per optimizer step: each window holds six batches.
    assert callback.updates == 1
    expected = expected_weights([[0, 0, 1, 1, 2, 2], [3, 3, 4, 4, 5, 5]])
    assert module.loss_weights == pytest.approx(expected)


class SkippingToyModule(ToyModule):
    """Skips (returns None from) the training step of the batch at step 1."""

    def training_step(self, batch, batch_idx):
        out = super().training_step(batch, batch_idx)
        return None if self.trainer.global_step == 1 else out


def test_a_skipped_training_step_is_counted_not_averaged():
    callback = DWAA(interval=4)
    trainer(4, callback).fit(SkippingToyModule())
    assert callback.skipped_batches == 1
    expected = np.mean([step_losses(s) for s in (0, 2, 3)], axis=0)
    assert list(callback.history[0].values()) == pytest.approx(expected.tolist())


def test_resume_from_a_checkpoint_continues_exactly(tmp_path):
    whole_module, whole = ToyModule(), DWAA(interval=3)
    trainer(12, whole).fit(whole_module)
    first = trainer(7, DWAA(interval=3))
    first.fit(ToyModule())
    first.save_checkpoint(tmp_path / "step7.ckpt")
    ckpt = torch.load(tmp_path / "step7.ckpt", weights_only=True)
    assert ckpt["callbacks"]["DWAA"]["last_step"] == 6
    module, resumed = ToyModule(), DWAA(interval=3)
    trainer(12, resumed).fit(module, ckpt_path=tmp_path / "step7.ckpt")
    assert module.seen[0][1] == pytest.approx(ckpt["callbacks"]["DWAA"]["weights"])
    assert resumed.state_dict() == whole.state_dict()
    assert module.loss_weights == whole_module.loss_weights


class RankedToyModule(ToyModule):
    """Each rank sees different losses (rank r: the table 5 r steps later) and saves its weights."""

    def __init__(self, out_dir: str) -> None:
        super().__init__()
        self.out_dir = out_dir

    def training_step(self, batch, batch_idx):
        step = self.trainer.global_step + 5 * self.global_rank
        losses = {n: torch.tensor(v) for n, v in zip(NAMES, step_losses(step), strict=True)}
        total = self.layer(batch[0]).pow(2).mean()
        return {"loss": total, "module_losses": losses}

    def on_train_end(self) -> None:
        torch.save(self.loss_weights, f"{self.out_dir}/rank{self.global_rank}.pt")


@pytest.mark.slow
def test_ddp_ranks_share_weights_from_summed_windows(tmp_path):
    callback = DWAA(interval=2)
    run = trainer(6, callback, strategy="ddp_spawn", devices=2, num_nodes=1)
    run.fit(RankedToyModule(str(tmp_path)))
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    assert ranks[0] == ranks[1]
    # Windows of 2 steps pool both ranks' batches: steps s (rank 0) and s + 5 (rank 1).
    windows = [[0, 1, 5, 6], [2, 3, 7, 8], [4, 5, 9, 10]]
    assert ranks[0] == pytest.approx(expected_weights(windows))
    assert ranks[0] != pytest.approx(expected_weights([[0, 1], [2, 3], [4, 5]]))
