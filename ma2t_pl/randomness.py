"""Deterministic randomness for attacks (training and evaluation) without touching the global RNG.

The norms of :mod:`ma2t_pl.adversary.norms` and :func:`ma2t_pl.adversary.pgd_attack` draw from
the global generator; :func:`seeded` saves the CPU generator (and that of the tensors' CUDA
device), seeds it and restores it afterwards, so a seed fixes an attack and the caller's random
stream is unchanged. :func:`mix_seed` makes the seed of one attack from the run seed and where
the attack is (a training step and rank, a sample's scene and frame).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


@contextmanager
def seeded(seed: int, device: torch.device) -> Iterator[None]:
    cpu_state = torch.get_rng_state()
    cuda = device.type == "cuda"
    if cuda:
        index = device.index if device.index is not None else torch.cuda.current_device()
        cuda_state = torch.cuda.get_rng_state(index)
    try:
        torch.default_generator.manual_seed(seed)
        if cuda:
            with torch.cuda.device(index):
                torch.cuda.manual_seed(seed)
        yield
    finally:
        torch.set_rng_state(cpu_state)
        if cuda:
            torch.cuda.set_rng_state(cuda_state, index)


SEED_FACTOR = 1_000_003
SCENE_FACTOR = 10_007
"""``outer_factor`` of a (scene, frame) position: more frames than any scene has."""


def mix_seed(seed: int, outer: int, inner: int, *, outer_factor: int, bits: int) -> int:
    """``(seed * 1_000_003 + outer * outer_factor + inner) mod 2**bits``: distinct run seeds,
    ``outer`` and ``inner`` indices give distinct seeds (``inner < outer_factor``)."""
    return (seed * SEED_FACTOR + outer * outer_factor + inner) % 2**bits


def generator(seed: int, device: torch.device) -> torch.Generator:
    """A fresh generator on ``device`` (the Square attack and the corruptions draw from it)."""
    return torch.Generator(device=device).manual_seed(seed)
