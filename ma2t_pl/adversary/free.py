"""Free adversarial training (Shafahi et al. 2019): the noise rides on the training backward.

There is no inner loop. Each minibatch is trained ``AdversaryConfig.replays`` (m) times in a
row; every replay is one forward with the carried noise at every point and one backward that
gives both the parameter gradients (the optimizer steps on them) and the noise gradient, on
which the noise takes one step (:func:`~ma2t_pl.adversary.pgd.ascent_step`, ``step_factor *
eps``, default eps) and is projected. The noise is carried to the next replay and to the next
batch (other samples: Shafahi et al.'s choice), starting from zero. When the next batch's tensor
at a point has another shape, the carried noise is cut to its batch size if only that differs,
else restarted from zero.

How the replays happen in Lightning: the train loader yields every batch m times
(``NuScenesDataModule.batch_replays``, which :class:`~ma2t_pl.lightning_module.DrivingModule`
sets in ``setup``), so each replay is an ordinary training step with automatic optimization.
Then ``global_step`` counts replays (optimizer steps), the LR schedule (built on
``estimated_stepping_batches``, m times the batches) and DWAA's windows run per replay, every
replay is logged, gradient clipping and accumulation work as for any step, and a checkpoint
between two replays resumes at the next replay (the loader's position counts replays, the
carried noise is in the checkpoint: :meth:`FreeNoise.state_dict`). The noise step happens in
the LightningModule's ``on_after_backward``, from the gradient the backward left on the noise
leaves. An epoch is m passes over the data: for the cost of E clean epochs train E / m epochs.
Under DDP each rank carries the noise of its own batches; the checkpoint holds every rank's.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from ma2t_pl.adversary.config import AdversaryConfig
from ma2t_pl.adversary.pgd import ValueRange, ascent_step, clip_to_range
from ma2t_pl.injection import EndToEndModel, NoiseInjector


class FreeNoise:
    """The carried noise of free training: hand out an injector, step after the backward."""

    def __init__(self, config: AdversaryConfig, model: EndToEndModel) -> None:
        if config.schedule != "free":
            raise ValueError(f"FreeNoise needs schedule 'free', got {config.schedule!r}")
        self.norms = config.norms()
        self.ranges: dict[str, ValueRange] = {
            name: model.point(name).value_range for name in self.norms
        }
        self.carried: dict[str, Tensor] = {}
        self.steps = 0
        self._pending: NoiseInjector | None = None

    def injector(self) -> NoiseInjector:
        """The noise of the next training forward: the carried noise as leaves needing grad."""

        def init(name: str, x: Tensor) -> Tensor:
            return clip_to_range(self._fit(self.carried.get(name), x), x, self.ranges[name])

        self._pending = NoiseInjector(set(self.norms), init=init, requires_grad=True)
        return self._pending

    @staticmethod
    def _fit(delta: Tensor | None, x: Tensor) -> Tensor:
        if delta is None:
            return torch.zeros_like(x)
        if delta.shape[1:] == x.shape[1:] and delta.shape[0] >= x.shape[0]:
            return delta[: x.shape[0]].to(x.device, x.dtype)
        return torch.zeros_like(x)

    def ascend(self) -> None:
        """One step of every point's noise up the gradient the training backward left on it
        (a point the backward did not reach keeps its noise)."""
        injector, self._pending = self._pending, None
        if injector is None:
            return
        with torch.no_grad():
            for name, norm in self.norms.items():
                delta = injector.noise.get(name)
                if delta is None or delta.grad is None:
                    continue
                new = ascent_step(norm, delta, delta.grad, injector.clean[name], self.ranges[name])
                self.carried[name] = new.detach()
        self.steps += 1

    def state_dict(self) -> dict[str, Any]:
        return {
            "carried": {k: v.detach().cpu() for k, v in self.carried.items()},
            "steps": self.steps,
        }

    def load_state_dict(self, state: Mapping[str, Any], device: torch.device | None = None) -> None:
        unknown = set(state["carried"]) - set(self.norms)
        if unknown:
            raise ValueError(
                f"the checkpoint's free-training noise has points {sorted(unknown)} that "
                f"AdversaryConfig.points does not: resume with the same points"
            )
        self.carried = {k: v.to(device) if device else v for k, v in state["carried"].items()}
        self.steps = int(state["steps"])
        self._pending = None
