"""Put a model in attack mode for the inner maximisation, and always put it back.

Attack mode means: BatchNorm/dropout in eval (``bn_mode="eval"``, the default, so attack forwards
neither move BatchNorm running statistics nor draw dropout masks) or left as they are
(``"train"``), and gradients enabled (a validation loop may run under ``no_grad``). Parameters'
``requires_grad`` flags are never changed by the attack: the inner loop asks autograd for the
noise gradients only, so parameter ``.grad`` stays untouched. The flags and every submodule's
training flag are snapshotted and restored on exit, even on error, in case the model's own
forward changes them.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn


@contextmanager
def attack_mode(model: nn.Module, bn_mode: str = "eval") -> Iterator[nn.Module]:
    if bn_mode not in ("eval", "train"):
        raise ValueError(f"attack_mode: bn_mode must be 'eval' or 'train', got {bn_mode!r}")
    if torch.is_inference_mode_enabled():
        raise RuntimeError(
            "the adversary needs autograd, but it runs under torch.inference_mode; "
            "use Trainer(inference_mode=False) for validate/test with attacks"
        )
    training = [(m, m.training) for m in model.modules()]
    grad_flags = [(p, p.requires_grad) for p in model.parameters()]
    try:
        if bn_mode == "eval":
            model.eval()
        with torch.enable_grad():
            yield model
    finally:
        for module, flag in training:
            module.training = flag
        for param, flag in grad_flags:
            param.requires_grad_(flag)
