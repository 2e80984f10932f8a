"""Samples of the spec layout: a scene preprocessed into cached arrays, the dataset over them.

:func:`preprocess_scene` turns one scene of the tables into its targets (one array per key,
stacked over the samples) and its resized images (uint8 ``[S, N, 3, H, W]``), which the
datamodule stores in the cache; :class:`NuScenesSamples` serves samples from those files
(``__getitem__`` only slices, the images memory-mapped); :func:`collate_samples` stacks samples
into a batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from datamodules import cache, map_raster, targets
from datamodules.nuscenes_reader import NuScenesTables, load_image
from datamodules.spec import CAMERA_NAMES, MAX_HISTORY, BEVGrid

PACKED = ("map_masks", "occ_future")  # bit-packed along the last axis in the cache
STRINGS = ("sample_token", "scene_token")


def preprocess_scene(
    tables: NuScenesTables,
    scene_index: int,
    layers: map_raster.MapLayers,
    image_size: tuple[int, int],
    grid: BEVGrid,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """All targets of one scene stacked over its samples, and its images uint8 [S, N, 3, H, W]."""
    scene = tables.scene_inputs(scene_index)
    tokens = tables.scene_samples[scene_index]
    rows: list[dict[str, np.ndarray]] = []
    images = np.zeros((len(tokens), len(CAMERA_NAMES), 3, image_size[1], image_size[0]), np.uint8)
    for frame, token in enumerate(tokens):
        cams = tables.cameras(token)
        row = targets.sample_targets(scene, frame, grid)
        row.update(targets.scenario_targets(scene, frame))
        row.update(map_raster.map_targets(layers, scene.lidar2global[frame], grid))
        row.update(
            targets.camera_targets(
                scene.lidar2global[frame],
                np.stack([c.cam2global for c in cams]),
                np.stack([c.intrinsic for c in cams]),
                np.array([c.size for c in cams], np.float64),
                image_size,
            )
        )
        for k, cam in enumerate(cams):
            images[frame, k] = load_image(cam.image_path, cam.size, image_size).transpose(2, 0, 1)
        rows.append(row)
    arrays = {key: np.stack([r[key] for r in rows]) for key in rows[0]}
    for key in PACKED:
        arrays[key] = np.packbits(arrays[key].astype(bool), axis=-1)
    arrays["timestamp"] = scene.timestamps
    arrays["sample_token"] = np.array(tokens, dtype=str)
    arrays["scene_token"] = np.array([tables.scenes[scene_index]["token"]] * len(tokens), str)
    return arrays, images


class NuScenesSamples(Dataset):
    """The cached samples of some scenes; ``__getitem__`` slices in-memory arrays and mmaps.

    ``history=T`` adds the previous ``T`` keyframes of the same scene, nearest first (``prev_*``
    keys of the spec), for temporal models; before a scene's first frame that frame repeats
    itself with ``prev_valid`` False. ``frame_stride=k`` keeps every k-th sample of each scene
    (its history still comes from every keyframe).
    """

    def __init__(
        self,
        folder: Path,
        scenes: Sequence[dict[str, Any]],
        grid: BEVGrid,
        history: int = 0,
        frame_stride: int = 1,
    ) -> None:
        if not 0 <= history <= MAX_HISTORY:
            raise ValueError(
                f"history must be 0 to {MAX_HISTORY} previous keyframes, got {history}"
            )
        self.folder = Path(folder)
        self.scenes = list(scenes)
        self.grid = grid
        self.history = history
        self.arrays = [cache.load_npz(self.folder / s["targets"]) for s in self.scenes]
        if frame_stride < 1:
            raise ValueError(f"data.val_stride must be >= 1, got {frame_stride}")
        self.index = [
            (k, f) for k, s in enumerate(self.scenes) for f in range(0, s["samples"], frame_stride)
        ]
        self._images: dict[int, np.ndarray] = {}

    @property
    def scene_lengths(self) -> list[int]:
        return [sum(k == scene for k, _ in self.index) for scene in range(len(self.scenes))]

    def __len__(self) -> int:
        return len(self.index)

    def _scene_images(self, k: int) -> np.ndarray:
        if k not in self._images:  # opened lazily so each worker maps its own view
            self._images[k] = np.load(
                self.folder / self.scenes[k]["images"], mmap_mode="r", allow_pickle=False
            )
        return self._images[k]

    def __getitem__(self, i: int) -> dict[str, Any]:
        k, frame = self.index[i]
        arr = self.arrays[k]
        sample: dict[str, Any] = {}
        for key, value in arr.items():
            if key in STRINGS:
                sample[key] = str(value[frame])
            elif key in PACKED:
                bits = np.unpackbits(value[frame], axis=-1, count=self.grid.width)
                sample[key] = torch.from_numpy(bits.astype(np.float32))
            else:
                sample[key] = torch.from_numpy(np.array(value[frame]))
        sample["agent_mask"] = sample["agent_mask"].bool()
        img = np.asarray(self._scene_images(k)[frame], dtype=np.float32) / 255.0
        sample["img"] = torch.from_numpy(img)
        sample["scene_index"] = torch.tensor(self.scenes[k]["index"], dtype=torch.int64)
        sample["frame_index"] = torch.tensor(frame, dtype=torch.int64)
        if self.history:
            sample.update(self._previous(k, frame))
        return sample

    def _previous(self, k: int, frame: int) -> dict[str, torch.Tensor]:
        steps = range(1, self.history + 1)
        prev = [max(frame - s, 0) for s in steps]
        arr = self.arrays[k]
        images = self._scene_images(k)
        img = np.stack([np.asarray(images[f], dtype=np.float32) / 255.0 for f in prev])
        now = np.linalg.inv(np.asarray(arr["lidar2global"][frame], dtype=np.float64))
        before = np.stack([np.asarray(arr["lidar2global"][f], dtype=np.float64) for f in prev])
        return {
            "prev_img": torch.from_numpy(img),
            "prev_lidar2img": torch.from_numpy(np.stack([arr["lidar2img"][f] for f in prev])),
            "prev2lidar": torch.from_numpy((now @ before).astype(np.float32)),
            "prev_valid": torch.tensor([frame - s >= 0 for s in steps]),
        }


def collate_samples(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors along a new batch axis; strings become lists (spec batch layout)."""
    out: dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        out[key] = torch.stack(values) if isinstance(values[0], torch.Tensor) else values
    return out
