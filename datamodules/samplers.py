"""Which samples a rank reads: the train shuffle that resumes, whole val scenes under DDP.

:class:`ResumableSampler` (train): this rank's share of a shuffle fixed by ``(seed, epoch)``,
which can skip the part of an epoch a resumed run already trained. :class:`SceneBlockSampler`
(val and test under DDP): a ``DistributedSampler`` that gives each rank whole scenes without
padding; Lightning 2.6 (``data_connector._requires_distributed_sampler``) leaves a loader alone
whose sampler already is a ``DistributedSampler``, so no eval sample is duplicated. Ranks may
get different numbers of batches: reduce metrics at epoch end (torchmetrics), not with
per-step ``sync_dist``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
from torch.utils.data import Dataset, DistributedSampler

from datamodules.samples import NuScenesSamples


class SceneBlockSampler(DistributedSampler):
    """Eval sampler for DDP: each rank gets consecutive whole scenes, in order, none repeated.

    Scene ``s`` goes to the rank whose share of the samples holds the scene's midpoint, so ranks
    get about the same number of samples and a metric that follows instances never sees a scene
    split across ranks.
    """

    def __init__(self, dataset: NuScenesSamples, num_replicas: int, rank: int) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=False)
        lengths = np.array(dataset.scene_lengths)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        owner = self.owners(dataset.scene_lengths, num_replicas)
        self.indices = [
            int(i)
            for s, start in enumerate(starts)
            if owner[s] == rank
            for i in range(start, start + lengths[s])
        ]
        self.num_samples = len(self.indices)
        self.total_size = int(lengths.sum())

    @staticmethod
    def owners(scene_lengths: Sequence[int], num_replicas: int) -> np.ndarray:
        """The rank of every scene."""
        lengths = np.array(scene_lengths, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        total = max(int(lengths.sum()), 1)
        owner = ((starts + lengths / 2) * num_replicas) // total
        return np.minimum(owner, num_replicas - 1).astype(np.int64)

    @classmethod
    def check_every_rank_has_data(cls, dataset: NuScenesSamples, num_replicas: int) -> None:
        """Raise, on every rank alike, when some rank would get no eval sample.

        Lightning refuses a zero-length eval loader on one rank only ("DataLoader within local
        rank has zero length") and the other ranks then die waiting for it; this check uses
        nothing rank-specific, so all ranks stop at once with the same message.
        """
        owner = cls.owners(dataset.scene_lengths, num_replicas)
        lengths = np.array(dataset.scene_lengths, dtype=np.int64)
        samples = [int(lengths[owner == r].sum()) for r in range(num_replicas)]
        empty = [r for r, n in enumerate(samples) if n == 0]
        if empty:
            scenes = len(dataset.scene_lengths)
            raise ValueError(
                f"DDP with {num_replicas} processes (trainer.devices x trainer.num_nodes) gives "
                f"each rank whole val scenes, but the val split has {scenes} scene(s) "
                f"({len(dataset)} samples), which leave rank(s) {empty} without a val batch: "
                f"give the val split at least {num_replicas} scenes (data.val_scenes with "
                "data.split: tail), validate or evaluate on fewer devices, or turn a fit's "
                "validation off (--trainer.limit_val_batches 0)"
            )

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return self.num_samples


class ResumableSampler(DistributedSampler):
    """Train sampler: this rank's share of a shuffle fixed by ``(seed, epoch)``.

    The datamodule passes the ``seed_everything`` seed, as Lightning's own DDP sampler does.
    Lightning calls ``set_epoch`` before every epoch; ``skip`` drops the first samples of the
    next pass once (a resumed run's already trained part of the epoch). It is a
    ``DistributedSampler``, so Lightning's DDP leaves it alone (one path for 1 and N processes).
    """

    def __init__(self, dataset: Dataset, num_replicas: int, rank: int, seed: int) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed)
        self.skip = 0

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())
        skip, self.skip = self.skip, 0
        return iter(indices[skip:])
