"""The train loader that saves its place in the epoch, and the seed of every loader worker."""

from __future__ import annotations

import random
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from datamodules.samplers import ResumableSampler


def seed_worker(worker_id: int, base: int, rank: int) -> None:
    """``worker_init_fn`` of every loader: torch, numpy and ``random`` in loader worker
    ``worker_id`` of ``rank`` start from a seed fixed by ``(base, rank, worker_id)``, whoever
    builds the loader (LightningCLI seeds workers too, a plain Trainer or ``ma2t evaluate`` does
    not). The samples draw no random numbers today; this keeps a future augmentation
    reproducible."""
    seed = (base * 1_000_003 + rank * 1_009 + worker_id) % 2**32
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


class ResumableLoader(DataLoader):
    """Train loader whose place in the epoch is saved in and restored from checkpoints.

    Lightning does not prefetch from a loader with a length, so the batches yielded so far are the
    batches trained so far. A state saved after the epoch's last batch resumes at the start of
    the next epoch. ``load_state_dict`` sets absolute values, so applying a state twice is
    harmless.

    The state goes into checkpoints twice: Lightning saves ``_Stateful`` train loaders with the
    fit loop, but (Lightning issue #20550, open in 2.6) never loads them back when
    ``configure_optimizers`` asked for ``trainer.estimated_stepping_batches``, as ours does; so
    :class:`NuScenesDataModule` also saves it in its own ``state_dict`` and applies it to the
    train loader it builds after a restore.

    ``replays`` > 1 yields every batch that many times in a row (free adversarial training,
    :mod:`ma2t_pl.adversary.free`), loaded once; the length and the place in the epoch then
    count replays, so a state saved between two replays of a batch resumes at the next one.
    """

    sampler: ResumableSampler

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if not isinstance(self.sampler, ResumableSampler):
            raise TypeError(f"ResumableLoader needs a ResumableSampler, got {type(self.sampler)}")
        self.batches_done = 0
        self.replays = 1
        self._replay_offset = 0  # replays of the first batch already trained (a resume)

    def __len__(self) -> int:
        return super().__len__() * self.replays

    def __iter__(self) -> Iterator[Any]:
        assert self.batch_size is not None
        offset, self._replay_offset = self._replay_offset, 0
        self.batches_done = self.sampler.skip // self.batch_size * self.replays + offset
        for batch in super().__iter__():
            for _ in range(offset, self.replays):
                self.batches_done += 1
                yield batch
            offset = 0

    def state_dict(self) -> dict[str, int]:
        state = {"epoch": self.sampler.epoch, "batches_done": self.batches_done}
        if self.replays != 1:  # only free training's loaders replay; others keep the plain state
            state["replays"] = self.replays
        return state

    def load_state_dict(self, state: dict[str, int]) -> None:
        assert self.batch_size is not None
        saved = int(state.get("replays", 1))
        if saved != self.replays:
            raise ValueError(
                f"the checkpoint's train loader replayed each batch {saved} time(s), this run "
                f"{self.replays} (AdversaryConfig.replays of schedule 'free'): resume with the "
                "same setting"
            )
        epoch, done = int(state["epoch"]), int(state["batches_done"])
        if done >= len(self):
            epoch, done = epoch + 1, 0
        self.sampler.set_epoch(epoch)
        self.sampler.skip = done // self.replays * self.batch_size
        self._replay_offset = done % self.replays
        self.batches_done = done
