"""Dynamic Weight Accumulation Adaptation (DWAA): the module loss weights of MA2T.

Every ``interval`` optimizer steps the callback turns the recent change of each module's
*unweighted* loss into new weights and writes them to ``pl_module.loss_weights``, which the
LightningModule uses for the outer loss and the adversary's objective.

Two rules:

``rule="paper"`` (default), the paper's equations (Method, DWAA). Windows of ``interval`` steps;
``L_j(t)`` is the mean of module ``j``'s finite losses in window ``t``. At the end of window
``t-1``::

    R_j     = L_j(t-1) / L_j(t-2)
    gamma_j = exp((R_j - mean(R)) / std(R))      std: population (ddof 0)
    alpha_j = N gamma_j / sum_k gamma_k
    W_j    <- r W_j + (1 - r) alpha_j            r = 0.2, W_j = 1 at the start

so the first update comes at the end of the second window (step ``2 * interval``).

``rule="reference"``, the public MA2T code (``epoch_based_runner.py``): at every ``interval``-th
step it takes the single-batch losses of that step; once two such snapshots exist (``interval``
steps apart) ``R_j = L_j(past1) / (L_j(past2) + 1e-6)``, computed *before* the current snapshot
is recorded, so the update at step ``k`` uses the batches of steps ``k - interval`` and
``k - 2 interval``. Then ``W = N * floor(softmax(R / T))`` with ``T = 100`` and a floor of 0.08
(entries below it are raised to it and the excess is taken evenly from the others); there is no
accumulation (the code's smoothing branch never runs). The code counts the batch index within an
epoch (it also fires at batch 0 of every epoch); this callback counts global steps for both rules.

The two differ a lot. Standardising the ratios gives ``z_j`` with mean 0 and std 1 whatever the
spread of ``R``, so the paper's ``alpha`` is far from 1 even when all losses fall at nearly the
same rate, and ``W`` moves 80% of the way to it at each update: weights of about 0.3 to 2.6. With
``T = 100`` the reference softmax sees ``R / 100`` close to ``1 / 100`` for every module and stays
almost uniform, which matches the paper's weight figure (0.98 to 1.02), not its equations.

Guards: ``std(R) = 0`` gives ``gamma = 1`` (weights move towards 1); ``(R - mean) / std`` is at
most ``sqrt(N - 1)`` in size so ``exp`` cannot overflow; non-finite losses are left out of the
window sums and counted in ``nonfinite``; a ratio whose numerator or denominator is missing, zero
or non-finite is 1. Under DDP each batch's sums, counts and non-finite flags are summed over
ranks as the batch is observed (one small all-reduce per training batch, the same on every
rank), so every rank holds the same state at every step, open window included: the checkpoint,
which rank 0 writes, resumes every rank exactly. State is plain Python (floats, ints, lists,
dicts) for ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor

RULES: tuple[str, ...] = ("paper", "reference")
REFERENCE_DENOMINATOR_EPS = 1e-6

Reduce = Callable[[Tensor], Tensor]


def safe_ratio(numerator: float, denominator: float) -> float:
    """``numerator / denominator``, or 1 when either is non-finite or the denominator is 0."""
    if not (math.isfinite(numerator) and math.isfinite(denominator)) or denominator == 0:
        return 1.0
    ratio = numerator / denominator
    return ratio if math.isfinite(ratio) else 1.0


def paper_alpha(ratios: Mapping[str, float]) -> dict[str, float]:
    """``alpha_j = N gamma_j / sum gamma``, ``gamma_j = exp((R_j - mean R) / std R)`` (ddof 0)."""
    values = list(ratios.values())
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / n)
    gamma = {j: 1.0 if std == 0 else math.exp((v - mean) / std) for j, v in ratios.items()}
    total = sum(gamma.values())
    return {j: n * g / total for j, g in gamma.items()}


def dwaa_update(
    weights: Mapping[str, float], ratios: Mapping[str, float], r: float
) -> dict[str, float]:
    """The paper's accumulation ``W_j <- r W_j + (1 - r) alpha_j``."""
    alpha = paper_alpha(ratios)
    return {j: r * weights[j] + (1 - r) * alpha[j] for j in weights}


def reference_weights(
    ratios: Mapping[str, float], temperature: float = 100.0, floor: float = 0.08
) -> dict[str, float]:
    """The public code's weights: ``N * floor(softmax(R / T))``, floor redistributed evenly."""
    names = list(ratios)
    n = len(names)
    top = max(ratios.values()) / temperature
    exp = [math.exp(ratios[j] / temperature - top) for j in names]
    total = sum(exp)
    soft = [e / total for e in exp]
    above = sum(1 for s in soft if s > floor)
    if above == 0:
        raise ValueError(f"reference rule: floor {floor} times {n} modules must stay below 1")
    soft = [max(s, floor) for s in soft]
    extra = sum(soft) - 1.0
    soft = [s - extra / above if s > floor else s for s in soft]
    return {j: n * s for j, s in zip(names, soft, strict=True)}


def _module_losses(outputs: Any) -> Mapping[str, Any] | None:
    """The module losses of one training_step result; None for a skipped step.

    Lightning hands a ``training_step`` that returned None to the callbacks as ``{"loss": None}``.
    """
    if outputs is None:
        return None
    if isinstance(outputs, Mapping):
        if "module_losses" in outputs:
            return outputs["module_losses"]
        if outputs.get("loss") is None:
            return None
    raise TypeError(
        "DWAA: training_step must return {'loss': ..., 'module_losses': {name: loss}} or None, "
        f"got {type(outputs).__name__}"
    )


class DWAA(pl.Callback):
    """Adapts ``pl_module.loss_weights`` every ``interval`` global steps (see module docstring).

    The LightningModule has ``module_names`` and a plain attribute ``loss_weights`` (a dict, not a
    buffer); its ``training_step`` returns ``{"loss": ..., "module_losses": {name: detached
    unweighted scalar}}`` or None for a skipped step. ``enabled=False`` keeps every weight at 1
    (the ablation without DWAA). ``temperature`` and ``floor`` belong to ``rule="reference"``.
    """

    def __init__(
        self,
        interval: int = 100,
        r: float = 0.2,
        enabled: bool = True,
        rule: str = "paper",
        temperature: float = 100.0,
        floor: float = 0.08,
    ) -> None:
        if isinstance(interval, bool) or not isinstance(interval, int) or interval <= 0:
            raise ValueError(f"DWAA.interval must be an integer > 0, got {interval!r}")
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0 <= r <= 1:
            raise ValueError(f"DWAA.r (time decay) must be in [0, 1], got {r!r}")
        if rule not in RULES:
            raise ValueError(f"DWAA.rule must be one of {', '.join(RULES)}, got {rule!r}")
        if not temperature > 0:
            raise ValueError(f"DWAA.temperature must be > 0, got {temperature!r}")
        if not 0 <= floor < 1:
            raise ValueError(f"DWAA.floor must be in [0, 1), got {floor!r}")
        self.interval = interval
        self.r = r
        self.enabled = enabled
        self.rule = rule
        self.temperature = temperature
        self.floor = floor
        self.weights: dict[str, float] = {}
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self.history: list[dict[str, float]] = []
        self.nonfinite: dict[str, int] = {}
        self.skipped_batches = 0
        self.updates = 0
        self.last_step = 0

    # -- the rule, independent of Lightning -------------------------------------------------

    def start(self, module_names: tuple[str, ...]) -> None:
        """Weights 1 for a fresh run; a restored state must name the same modules."""
        names = list(module_names)
        if not names:
            raise ValueError("DWAA: the LightningModule's module_names is empty")
        if not self.weights:
            self.weights = {name: 1.0 for name in names}
            self._reset_window()
            self.nonfinite = {name: 0 for name in names}
        elif list(self.weights) != names:
            raise ValueError(
                f"DWAA state holds weights for modules {list(self.weights)}, but the "
                f"LightningModule's module_names are {names}"
            )

    def observe(
        self,
        global_step: int,
        module_losses: Mapping[str, Tensor | float] | None,
        reduce: Reduce | None = None,
    ) -> bool:
        """Add one batch's losses; at a window end update the weights. True when they changed.

        ``global_step`` is the trainer's step after this batch. With gradient accumulation
        several batches share it; the window closes once, on the batch that reached a multiple
        of ``interval``. ``reduce`` sums a tensor over ranks (None: a single process).
        """
        if not self.enabled:
            return False
        if not self.weights:
            raise RuntimeError("DWAA.observe before DWAA.start: the module names are not known")
        if module_losses is None:
            self.skipped_batches += 1
        batch_sums, batch_counts = self._finite(module_losses, reduce)
        if self.rule == "paper":
            for name, value in batch_sums.items():
                self.sums[name] += value
                self.counts[name] += batch_counts[name]
        if global_step % self.interval != 0 or global_step == self.last_step:
            return False
        self.last_step = global_step
        if self.rule == "paper":
            means = self._means(self.sums, self.counts)
            self._reset_window()
            self.history = (self.history + [means])[-2:]
            if len(self.history) < 2:
                return False
            older, newer = self.history
            ratios = {j: safe_ratio(newer[j], older[j]) for j in self.weights}
            self.weights = dwaa_update(self.weights, ratios, self.r)
        else:
            snapshot = self._means(batch_sums, batch_counts)
            ready = len(self.history) == 2
            if ready:
                past2, past1 = self.history
                ratios = {
                    j: safe_ratio(past1[j], past2[j] + REFERENCE_DENOMINATOR_EPS)
                    for j in self.weights
                }
                self.weights = reference_weights(ratios, self.temperature, self.floor)
            self.history = (self.history + [snapshot])[-2:]
            if not ready:
                return False
        self.updates += 1
        return True

    def _finite(
        self, losses: Mapping[str, Tensor | float] | None, reduce: Reduce | None
    ) -> tuple[dict[str, float], dict[str, int]]:
        """One batch's finite-loss sums and counts per module, summed over ranks by ``reduce``
        (a skipped batch adds zeros, so every rank joins the same collective)."""
        names = list(self.weights)
        values = [0.0] * (3 * len(names))  # sums, finite counts, non-finite counts
        for i, name in enumerate(names if losses is not None else ()):
            if name not in losses:
                raise KeyError(
                    f"DWAA: training_step's module_losses has no {name!r}; "
                    f"got {', '.join(losses) or 'none'}"
                )
            value = float(losses[name])
            finite = math.isfinite(value)
            values[i] = value if finite else 0.0
            values[len(names) + i] = float(finite)
            values[2 * len(names) + i] = float(not finite)
        if reduce is not None:
            values = reduce(torch.tensor(values, dtype=torch.float64)).tolist()
        n = len(names)
        for i, name in enumerate(names):
            self.nonfinite[name] += int(values[2 * n + i])
        sums = {name: values[i] for i, name in enumerate(names)}
        counts = {name: int(values[n + i]) for i, name in enumerate(names)}
        return sums, counts

    @staticmethod
    def _means(sums: Mapping[str, float], counts: Mapping[str, int]) -> dict[str, float]:
        return {j: sums[j] / counts[j] if counts[j] else math.nan for j in sums}

    def _reset_window(self) -> None:
        self.sums = {name: 0.0 for name in self.weights}
        self.counts = {name: 0 for name in self.weights}

    # -- Lightning hooks --------------------------------------------------------------------

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # Lightning restores callback state (load_state_dict) before on_fit_start, so a resumed
        # run pushes its restored weights here.
        self.start(tuple(pl_module.module_names))
        self._push(pl_module)
        self._log(trainer)  # the starting weights: the weight figure begins at the first step

    def on_train_batch_end(
        self,
        trainer: pl.Trainer,
        pl_module: pl.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
    ) -> None:
        losses = _module_losses(outputs)
        device = pl_module.device

        def reduce(t: Tensor) -> Tensor:
            return trainer.strategy.reduce(t.to(device), reduce_op="sum")

        if self.observe(trainer.global_step, losses, reduce):
            self._push(pl_module)
            self._log(trainer)

    def _push(self, pl_module: pl.LightningModule) -> None:
        pl_module.loss_weights = dict(self.weights)

    def _log(self, trainer: pl.Trainer) -> None:
        metrics = {f"dwaa/w_{name}": w for name, w in self.weights.items()}
        for logger in trainer.loggers:
            logger.log_metrics(metrics, step=trainer.global_step)

    # -- checkpoint state -------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "rule": self.rule,
            "interval": self.interval,
            "weights": dict(self.weights),
            "sums": dict(self.sums),
            "counts": dict(self.counts),
            "history": [dict(h) for h in self.history],
            "nonfinite": dict(self.nonfinite),
            "skipped_batches": self.skipped_batches,
            "updates": self.updates,
            "last_step": self.last_step,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        for option in ("rule", "interval"):
            if state_dict[option] != getattr(self, option):
                raise ValueError(
                    f"DWAA.{option} is {getattr(self, option)!r}, but the checkpoint was made with "
                    f"{state_dict[option]!r}; resume with the same setting"
                )
        self.weights = dict(state_dict["weights"])
        self.sums = dict(state_dict["sums"])
        self.counts = dict(state_dict["counts"])
        self.history = [dict(h) for h in state_dict["history"]]
        self.nonfinite = dict(state_dict["nonfinite"])
        self.skipped_batches = int(state_dict["skipped_batches"])
        self.updates = int(state_dict["updates"])
        self.last_step = int(state_dict["last_step"])
