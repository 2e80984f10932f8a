"""Input conditions that ask how much a model looks at its cameras: other scenes' images, grey.

Both replace the camera images only (``img``, and ``prev_img`` of temporal models); every other
entry of a sample (ego status, command, calibration, targets) stays its own, so the metrics judge
the model's plan for the sample's own future from images that say nothing (``grey``) or something
wrong (``camera_shuffle``) about it.

- ``grey``: every camera pixel 0.5.
- ``camera_shuffle``: every evaluated sample gets the images of an evaluated sample of another
  scene, drawn uniformly (with replacement) by a generator seeded with the run seed. The mapping
  is fixed once over all the evaluated val samples, not per batch: the val loader keeps scene
  order, so a batch usually holds one scene. It needs samples of two scenes at least.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

GREY = 0.5
IMAGE_KEYS = ("img", "prev_img")
CONDITIONS: tuple[str, ...] = ("camera_shuffle", "grey")


def grey_images(batch: Mapping[str, Any]) -> dict[str, Any]:
    """``batch`` with every camera pixel (``img``, ``prev_img``) set to :data:`GREY`."""
    if not isinstance(batch.get("img"), Tensor):
        raise ValueError("grey: the batch needs 'img' as a tensor [B, N, 3, H, W]")
    out = dict(batch)
    for key in IMAGE_KEYS:
        if isinstance(batch.get(key), Tensor):
            out[key] = torch.full_like(batch[key], GREY)
    return out


def shuffle_donors(scenes: Sequence[int], seed: int) -> list[int]:
    """For every position ``i``, the position of a sample of another scene (``scenes[j] != scenes[i]``).

    Drawn uniformly among the other scenes' samples, scene by scene in sorted order, from one
    generator seeded with ``seed``: the same scenes and seed give the same mapping.
    """
    scene = torch.as_tensor(list(scenes), dtype=torch.int64)
    distinct = torch.unique(scene)  # sorted
    if len(distinct) < 2:
        which = f"scene {int(distinct[0])}" if len(distinct) else "no scene"
        raise ValueError(
            f"camera_shuffle: the evaluated val samples come from {which} only; it swaps in the "
            "images of another scene, so evaluate samples of two scenes at least (more "
            "--val-scenes, or more --limit-batches)"
        )
    g = torch.Generator().manual_seed(seed)
    donors = torch.empty_like(scene)
    for s in distinct:
        own = (scene == s).nonzero().flatten()
        others = (scene != s).nonzero().flatten()
        donors[own] = others[torch.randint(len(others), (len(own),), generator=g)]
    return donors.tolist()


def sample_keys(dataset: Any, indices: Sequence[int]) -> list[tuple[int, int]]:
    """``(scene_index, frame_index)`` of the dataset's samples at ``indices``.

    Read from the dataset's index where it has one (``NuScenesSamples``: ``index`` and
    ``scenes``), else from the samples themselves.
    """
    index, scenes = getattr(dataset, "index", None), getattr(dataset, "scenes", None)
    if isinstance(index, Sequence) and isinstance(scenes, Sequence):
        return [(int(scenes[index[i][0]]["index"]), int(index[i][1])) for i in indices]
    keys = []
    for i in indices:
        sample = dataset[i]
        if not isinstance(sample, Mapping) or not {"scene_index", "frame_index"} <= set(sample):
            raise ValueError(
                "camera_shuffle needs a val dataset of samples (dicts) with 'scene_index' and "
                "'frame_index'"
            )
        keys.append((int(sample["scene_index"]), int(sample["frame_index"])))
    return keys


class CameraShuffle:
    """A batch transform: each sample's camera images replaced by its donor's (module docstring).

    Args:
        dataset: the val dataset (``dataset[i]`` is one sample dict, as the loader's).
        indices: the dataset indices of the evaluated samples.
        seed: the run seed.
    """

    def __init__(self, dataset: Any, indices: Sequence[int], seed: int = 0) -> None:
        indices = [int(i) for i in indices]
        keys = sample_keys(dataset, indices)
        donors = shuffle_donors([scene for scene, _ in keys], seed)
        self.dataset = dataset
        self.donor: dict[tuple[int, int], int] = {
            key: indices[d] for key, d in zip(keys, donors, strict=True)
        }

    def __call__(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        if "scene_index" not in batch or "frame_index" not in batch:
            raise ValueError("camera_shuffle: the batch needs 'scene_index' and 'frame_index'")
        keys = [
            (int(s), int(f))
            for s, f in zip(
                batch["scene_index"].tolist(), batch["frame_index"].tolist(), strict=True
            )
        ]
        missing = [k for k in keys if k not in self.donor]
        if missing:
            raise ValueError(
                f"camera_shuffle: samples (scene, frame) {missing} are not among the evaluated "
                "samples its mapping was drawn over"
            )
        donors = [self.dataset[self.donor[k]] for k in keys]
        out = dict(batch)
        for key in IMAGE_KEYS:
            if not isinstance(batch.get(key), Tensor):
                continue
            own = batch[key]
            if any(not isinstance(d.get(key), Tensor) for d in donors):
                raise ValueError(f"camera_shuffle: the donor samples have no {key!r}")
            out[key] = torch.stack([d[key] for d in donors]).to(own.device, own.dtype)
            if out[key].shape != own.shape:
                raise ValueError(
                    f"camera_shuffle: donor {key!r} of shape {tuple(out[key].shape)} does not "
                    f"match the batch's {tuple(own.shape)}"
                )
        return out


def evaluated_indices(loader: Any, num_batches: int | float, world_size: int = 1) -> list[int]:
    """The dataset indices a validation run over ``loader`` judges.

    One process: those of its first ``num_batches`` batches. Under DDP the evaluation covers the
    whole val set (the runner refuses a batch limit there), so every rank draws the same mapping
    over all of it, whatever share of the scenes its own sampler holds.
    """
    dataset = getattr(loader, "dataset", None)
    batch_sampler = getattr(loader, "batch_sampler", None)
    if dataset is None or batch_sampler is None:
        raise ValueError(
            "camera_shuffle needs a val DataLoader over a dataset of samples with a batch size "
            "(it draws the donor images from the dataset)"
        )
    if world_size > 1:
        return list(range(len(dataset)))
    indices: list[int] = []
    for k, batch in enumerate(batch_sampler):
        if k >= num_batches:
            break
        indices.extend(int(i) for i in batch)
    return indices
