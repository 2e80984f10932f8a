"""Black-box transfer: perturbations made on a source model, stored, applied to target models.

The paper's black-box setting: the attacker has no gradients of the victim, so adversarial images
are generated on another model (same architecture vanilla, a traditionally adversarially trained
one, or the other architecture) and given to the victim. Only the image input can be perturbed.

Storage: one ``<sample_token>.npy`` per sample holding the image perturbation
``adv_img - img`` ``[N, 3, H, W]`` exactly as computed (float32, no rounding), written with
``numpy.save`` and read with ``allow_pickle=False``: plain arrays, no pickles, nothing executes
on load. A folder holds the perturbations of one (source model, attack) pair. The target sees
``img + stored`` for every sample, bitwise the stored perturbation on its clean images.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

TOKEN = re.compile(r"^[A-Za-z0-9_-]+$")


class PerturbationStore:
    """The stored image perturbations of one (source, attack) pair, keyed by sample token."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)

    def path(self, token: str) -> Path:
        if not TOKEN.match(token):
            raise ValueError(
                f"sample token {token!r} is not a plain name (letters, digits, '_', '-'); "
                "it cannot name a perturbation file"
            )
        return self.folder / f"{token}.npy"

    def save(self, token: str, delta: Tensor) -> Path:
        path = self.path(token)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, delta.detach().cpu().numpy(), allow_pickle=False)
        return path

    def load(self, token: str) -> Tensor:
        path = self.path(token)
        if not path.is_file():
            raise FileNotFoundError(
                f"no stored perturbation {path} for sample {token!r}: generate the transfer "
                "attack on the same split (and --limit-batches) as the evaluation"
            )
        return torch.from_numpy(np.load(path, allow_pickle=False))

    def save_batch(self, batch: Mapping[str, Any], adv_img: Tensor) -> None:
        """Store ``adv_img - img`` of every sample of a batch under its sample token."""
        delta = adv_img - batch["img"]
        for token, d in zip(_tokens(batch), delta, strict=True):
            self.save(token, d)

    def apply(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """``batch`` with ``img + stored perturbation`` per sample (on the images' device)."""
        img = batch["img"]
        deltas = []
        for token, clean in zip(_tokens(batch), img, strict=True):
            delta = self.load(token)
            if delta.shape != clean.shape:
                raise ValueError(
                    f"stored perturbation {self.path(token)} has shape {tuple(delta.shape)}, "
                    f"but the images of sample {token!r} have shape {tuple(clean.shape)} "
                    "(another image size?)"
                )
            deltas.append(delta.to(device=img.device, dtype=img.dtype))
        return {**batch, "img": img + torch.stack(deltas)}


def _tokens(batch: Mapping[str, Any]) -> list[str]:
    tokens = batch.get("sample_token")
    if not isinstance(tokens, (list, tuple)) or len(tokens) != batch["img"].shape[0]:
        raise ValueError("transfer attacks need the batch's 'sample_token' list, one per sample")
    return [str(t) for t in tokens]


def strongest(results: Mapping[str, Mapping[str, Any]], metric: str = "plan_l2_at_avg") -> str:
    """The label of the transferred attack with the highest ``metric`` on the target."""

    def value(label: str) -> float:
        v = results[label]["metrics"].get(metric)
        return float("-inf") if v is None else float(v)

    if not results:
        raise ValueError("no transfer results to choose the strongest attack from")
    return max(results, key=value)
