"""``NuScenesDataModule``: any nuScenes dataroot (synthetic or real) as batches of the spec layout.

``prepare_data`` (once per node) generates the embedded synthetic dataroot when none is given and
preprocesses every scene once into the content-keyed cache (:mod:`datamodules.cache`): targets as
one ``.npz`` per scene, images resized into one uint8 ``.npy`` per scene, memory-mapped, so
``__getitem__`` only slices. Train and val are split by scene: ``split="tail"`` makes the last
``val_scenes`` scenes (by name) the val set, ``split="official"`` uses the devkit's nuScenes split
(``mini_train``/``mini_val`` for v1.0-mini, ``train``/``val`` otherwise). The test loader reads
the val scenes (nuScenes test has no annotations).

The train loader is a :class:`ResumableLoader` over a :class:`ResumableSampler`: the shuffle of
epoch ``e`` depends only on ``(seed, e)`` (and the rank's share under DDP), and the loader's
position in the epoch goes into the checkpoint (Lightning's stateful-loader protocol), so a run
resumed from a mid-epoch checkpoint sees exactly the batches the uninterrupted run would have.

Val and test loaders keep scene order and are never shuffled. Under DDP they use
:class:`SceneBlockSampler`, a ``DistributedSampler`` that gives each rank whole scenes without
padding; Lightning 2.6 (``data_connector._requires_distributed_sampler``) leaves a loader alone
whose sampler already is a ``DistributedSampler``, so no eval sample is duplicated. Ranks may get
different numbers of batches: reduce metrics at epoch end (torchmetrics), not with per-step
``sync_dist``.
"""

from __future__ import annotations

import functools
import os
import random
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch import LightningDataModule
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from tqdm import tqdm

from datamodules import cache, map_raster, nuscenes_reader, targets, verify
from datamodules.nuscenes_reader import DatasetFormatError, NuScenesTables, load_image
from datamodules.spec import (
    CAMERA_NAMES,
    DEFAULT_IMAGE_SIZE,
    MAX_HISTORY,
    SYNTHETIC_SCENES,
    BEVGrid,
)

# Part of the synthetic dataroot's folder name: bump it whenever the generator writes other
# files for the same seed, so an older dataroot in the cache is never taken for the current one
# (v2: the CAN bus expansion, which gives the ego's speed at a scene's first sample; v3: lanes,
# their centrelines and the lane graph in the map expansion, every other file as in v2; v4: the
# scenario world: traffic lights, stop signs, brake lamps, the synthetic expansion's labels; v5:
# the manoeuvres: overtaking, merging and give-way scenes, their tags in the labels).
SYNTHETIC_FORMAT = "v5"
_PACKED = ("map_masks", "occ_future")  # bit-packed along the last axis in the cache
_STRINGS = ("sample_token", "scene_token")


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
    for key in _PACKED:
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
            if key in _STRINGS:
                sample[key] = str(value[frame])
            elif key in _PACKED:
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
    """

    sampler: ResumableSampler

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if not isinstance(self.sampler, ResumableSampler):
            raise TypeError(f"ResumableLoader needs a ResumableSampler, got {type(self.sampler)}")
        self.batches_done = 0

    def __iter__(self) -> Iterator[Any]:
        assert self.batch_size is not None
        self.batches_done = self.sampler.skip // self.batch_size
        for batch in super().__iter__():
            self.batches_done += 1
            yield batch

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.sampler.epoch, "batches_done": self.batches_done}

    def load_state_dict(self, state: dict[str, int]) -> None:
        assert self.batch_size is not None
        epoch, done = int(state["epoch"]), int(state["batches_done"])
        if done >= len(self):
            epoch, done = epoch + 1, 0
        self.sampler.set_epoch(epoch)
        self.sampler.skip = done * self.batch_size
        self.batches_done = done


def official_split(version: str) -> tuple[set[str], set[str]]:
    """The devkit's (train, val) scene names for a nuScenes version."""
    try:
        from nuscenes.utils.splits import create_splits_scenes
    except ImportError as err:
        raise ValueError(
            "split='official' needs nuscenes-devkit (pip install 'ma2t-pl[nuscenes]')"
        ) from err
    splits = create_splits_scenes(verbose=False)
    if version == "v1.0-mini":
        return set(splits["mini_train"]), set(splits["mini_val"])
    return set(splits["train"]), set(splits["val"])


class NuScenesDataModule(LightningDataModule):
    """Batches of the spec layout from a nuScenes dataroot, or from the embedded synthetic one.

    Args:
        dataroot: a nuScenes dataroot; ``None`` generates the synthetic one (``synthetic_scenes``
            scenes, ``seed``) under the cache root on first use.
        version: the table folder inside the dataroot.
        image_size: (width, height) the images are resized to; intrinsics follow.
        bev_grid: the BEV raster all map / occupancy targets use.
        cache_dir: cache root (default ``$MA2T_CACHE`` or ``~/.cache/ma2t-pl``).
        split: ``"tail"`` (last ``val_scenes`` scenes by name are val) or ``"official"``.
        generate_if_missing: also generate the synthetic dataroot at an explicit ``dataroot``
            that is absent. Off by default: a mistyped path to real data must fail, not quietly
            train on synthetic scenes (``dataroot: null`` always generates into the cache).
        history: previous keyframes per sample (0 to MAX_HISTORY; a model with ``history: T``
            needs ``T``).
        val_stride: keep every ``val_stride``-th sample of each val scene (1: all), so a short
            evaluation still covers every val scene and its scenarios instead of the first
            batches' one scene.
    """

    def __init__(
        self,
        dataroot: str | None = None,
        version: str = "v1.0-trainval",
        image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
        bev_grid: BEVGrid = BEVGrid(),  # noqa: B008 (frozen dataclass)
        batch_size: int = 4,
        num_workers: int = 2,
        cache_dir: str | None = None,
        split: str = "tail",
        val_scenes: int = 8,
        val_stride: int = 1,
        generate_if_missing: bool = False,
        synthetic_scenes: int = SYNTHETIC_SCENES,
        seed: int = 0,
        history: int = 0,
    ) -> None:
        super().__init__()
        if not 0 <= history <= MAX_HISTORY:
            raise ValueError(
                f"data.history must be 0 to {MAX_HISTORY} previous keyframes, got {history}"
            )
        if split not in ("tail", "official"):
            raise ValueError(f"split must be 'tail' or 'official', got {split!r}")
        if len(image_size) != 2 or min(image_size) <= 0:
            raise ValueError(f"image_size must be (width, height) > 0, got {image_size}")
        if val_stride < 1:
            raise ValueError(f"data.val_stride must be >= 1, got {val_stride}")
        if batch_size < 1 or num_workers < 0:
            raise ValueError("batch_size must be >= 1 and num_workers >= 0")
        self.version = version
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.grid = bev_grid
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.cache_root = Path(cache_dir) if cache_dir else cache.default_cache_root()
        self.split = split
        self.val_scenes = val_scenes
        self.val_stride = val_stride
        self.synthetic_scenes = synthetic_scenes
        self.seed = seed
        self.history = history
        self.generate_if_missing = generate_if_missing or not dataroot
        self.dataroot = Path(dataroot) if dataroot else self._synthetic_root()
        self.train_set: NuScenesSamples | None = None
        self.val_set: NuScenesSamples | None = None
        self._train_loader: ResumableLoader | None = None
        self._train_position: dict[str, int] | None = None  # restored, for the next train loader

    def _synthetic_root(self) -> Path:
        name = f"synthetic-{SYNTHETIC_FORMAT}-{self.seed}-{self.synthetic_scenes}"
        if self.image_size != DEFAULT_IMAGE_SIZE:
            name += f"-{self.image_size[0]}x{self.image_size[1]}"
        return self.cache_root / name

    def _ensure_dataroot(self) -> None:
        if self.dataroot.exists():
            return
        if not self.generate_if_missing:
            raise DatasetFormatError(
                f"data.dataroot {str(self.dataroot)!r} does not exist. Give the folder that "
                f"holds {self.version}/ (and samples/, maps/), or dataroot: null for the "
                "synthetic scenes in the cache, or make synthetic ones there with "
                f"`ma2t data generate --out {self.dataroot}` (or data.generate_if_missing: true)"
            )
        from datamodules.generate import generate_dataroot

        tmp = self.dataroot.with_name(f".{self.dataroot.name}.tmp-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.parent.mkdir(parents=True, exist_ok=True)
        try:
            generate_dataroot(
                tmp, self.synthetic_scenes, self.seed, image_size=self.image_size,
                version=self.version,
            )  # fmt: skip
            os.rename(tmp, self.dataroot)
        except OSError:
            if not self.dataroot.exists():
                raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def cache_folder(self) -> Path:
        """The cache folder of this dataroot and these settings.

        Its key covers every input of the preprocessing (:mod:`datamodules.cache`): the bytes of
        the tables, map expansion, CAN bus and synthetic expansion files, the size and mtime of every key-frame camera
        image the tables name, the target code, ``cache.PREPROCESS_VERSION`` and the settings.
        The image list is a function of the table bytes, so it is kept per table digest and the
        tables are parsed for it once, not at every start.
        """
        if not self.dataroot.is_dir():
            raise DatasetFormatError(f"dataroot {str(self.dataroot)!r} does not exist")
        table_dir = self.dataroot / self.version
        files = [table_dir / f"{t}.json" for t in nuscenes_reader.TABLES]
        for f in files:
            if not f.is_file():
                raise DatasetFormatError(f"missing nuScenes table {str(f)!r}")
        maps = sorted((self.dataroot / "maps" / "expansion").glob("*.json"))
        can_bus = sorted((self.dataroot / "can_bus").glob("*_pose.json"))
        can_bus += sorted((self.dataroot / "synthetic").glob("*.json"))  # scenario labels
        code = [Path(m.__file__) for m in (nuscenes_reader, targets, map_raster)]
        tables = cache.files_digest(files, self.dataroot)
        images = cache.memo_json(
            self.cache_root / "camera_files",
            f"{tables}-{self.version}",
            lambda: verify.camera_files(self.dataroot, self.version),
        )
        key = cache.cache_key(
            {
                "tables": tables,
                "maps_can_bus": cache.files_digest(maps + can_bus, self.dataroot),
                "images": cache.stat_digest(images, self.dataroot),
                "code": cache.files_digest(code, code[0].parent),
                "version": self.version,
                "image_size": list(self.image_size),
                "grid": [self.grid.x_min, self.grid.x_max, self.grid.y_min, self.grid.y_max,
                         self.grid.resolution],
            }
        )  # fmt: skip
        return self.cache_root / "targets" / key

    def build_cache(self) -> Path:
        """Preprocess every scene into the cache unless a finished cache exists; return it."""
        folder = self.cache_folder()
        if cache.read_manifest(folder) is not None:
            return folder
        tables = NuScenesTables(self.dataroot, self.version)
        layers: dict[str, map_raster.MapLayers] = {}
        scenes = []
        for i, scene in enumerate(tqdm(tables.scenes, desc="preprocessing scenes", unit="scene")):
            location = tables.location(i)
            if location not in layers:
                layers[location] = map_raster.load_map_expansion(tables.map_file(location))
            stem = f"scene_{i:04d}"
            arrays, images = preprocess_scene(
                tables, i, layers[location], self.image_size, self.grid
            )
            cache.save_npz(folder / f"{stem}.npz", arrays)
            cache.save_npy(folder / f"{stem}_img.npy", images)
            scenes.append(
                {
                    "index": i,
                    "name": scene["name"],
                    "token": scene["token"],
                    "samples": len(images),
                    "targets": f"{stem}.npz",
                    "images": f"{stem}_img.npy",
                }
            )
        cache.write_manifest(
            folder, {"dataroot": str(self.dataroot), "version": self.version, "scenes": scenes}
        )
        return folder

    def prepare_data(self) -> None:
        self._ensure_dataroot()
        self.build_cache()

    def _split(self, scenes: list[dict[str, Any]]) -> tuple[list[dict], list[dict]]:
        if self.split == "official":
            train_names, val_names = official_split(self.version)
            train = [s for s in scenes if s["name"] in train_names]
            val = [s for s in scenes if s["name"] in val_names]
        else:
            if not 0 < self.val_scenes < len(scenes):
                raise ValueError(
                    f"val_scenes={self.val_scenes} must be between 1 and the number of scenes "
                    f"minus one ({len(scenes) - 1}) for {str(self.dataroot)!r}"
                )
            ordered = sorted(scenes, key=lambda s: s["name"])
            train, val = ordered[: -self.val_scenes], ordered[-self.val_scenes :]
        if not train or not val:
            raise ValueError(f"split {self.split!r} leaves no train or no val scenes")
        return train, val

    def setup(self, stage: str | None = None) -> None:
        self._ensure_dataroot()
        folder = self.build_cache()
        manifest = cache.read_manifest(folder)
        assert manifest is not None
        train, val = self._split(manifest["scenes"])
        self.train_set = NuScenesSamples(folder, train, self.grid, self.history)
        self.val_set = NuScenesSamples(folder, val, self.grid, self.history, self.val_stride)

    def _loader(self, dataset: NuScenesSamples | None, train: bool) -> DataLoader:
        if dataset is None:
            raise RuntimeError("call setup() before asking for a dataloader")
        trainer = self.trainer
        world, rank = (trainer.world_size, trainer.global_rank) if trainer else (1, 0)
        sampler: DistributedSampler | None = None
        loader_class = DataLoader
        seed = int(os.environ.get("PL_GLOBAL_SEED", 0))  # as Lightning's own DDP sampler
        if train:
            sampler = ResumableSampler(dataset, world, rank, seed=seed)
            loader_class = ResumableLoader
        elif world > 1:
            SceneBlockSampler.check_every_rank_has_data(dataset, world)
            sampler = SceneBlockSampler(dataset, world, rank)
        return loader_class(
            dataset,
            batch_size=self.batch_size,
            sampler=sampler,
            num_workers=self.num_workers,
            collate_fn=collate_samples,
            persistent_workers=self.num_workers > 0,
            drop_last=False,
            worker_init_fn=functools.partial(seed_worker, base=seed, rank=rank),
        )

    def train_dataloader(self) -> DataLoader:
        loader = self._loader(self.train_set, train=True)
        assert isinstance(loader, ResumableLoader)
        if self._train_position is not None:
            loader.load_state_dict(self._train_position)
            self._train_position = None
        self._train_loader = loader
        return loader

    def state_dict(self) -> dict[str, Any]:
        """The train loader's place in the epoch (see :class:`ResumableLoader`)."""
        if self._train_loader is None:
            return {}
        return {"train_loader": self._train_loader.state_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        # Lightning restores the datamodule before it builds the train loader, so the position is
        # applied in train_dataloader().
        if "train_loader" in state_dict:
            self._train_position = dict(state_dict["train_loader"])

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, train=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, train=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, train=False)
