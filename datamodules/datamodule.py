"""``NuScenesDataModule``: any nuScenes dataroot (synthetic or real) as batches of the spec layout.

``prepare_data`` (once per node) generates the embedded synthetic dataroot when none is given and
preprocesses every scene once into the content-keyed cache (:mod:`datamodules.cache`): targets as
one ``.npz`` per scene, images resized into one uint8 ``.npy`` per scene, memory-mapped, so
``__getitem__`` only slices. Train and val are split by scene: ``split="tail"`` makes the last
``val_scenes`` scenes (by name) the val set, ``split="official"`` uses the devkit's nuScenes split
(``mini_train``/``mini_val`` for v1.0-mini, ``train``/``val`` otherwise). The test loader reads
the val scenes (nuScenes test has no annotations).

The samples are :mod:`datamodules.samples`' (preprocessed by :func:`preprocess_scene` into the
cache). The train loader is a :class:`~datamodules.loaders.ResumableLoader` over a
:class:`~datamodules.samplers.ResumableSampler`: the shuffle of epoch ``e`` depends only on
``(seed, e)`` (and the rank's share under DDP), and the loader's position in the epoch goes into
the checkpoint (Lightning's stateful-loader protocol), so a run resumed from a mid-epoch
checkpoint sees exactly the batches the uninterrupted run would have. Val and test loaders keep
scene order and are never shuffled; under DDP they use
:class:`~datamodules.samplers.SceneBlockSampler` (whole scenes per rank).
"""

from __future__ import annotations

import functools
import os
import shutil
from pathlib import Path
from typing import Any

from lightning.pytorch import LightningDataModule
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from datamodules import cache, map_raster, nuscenes_reader, samples, scene_files, targets, verify
from datamodules.errors import DatasetFormatError
from datamodules.loaders import ResumableLoader, seed_worker
from datamodules.nuscenes_reader import NuScenesTables
from datamodules.samplers import ResumableSampler, SceneBlockSampler
from datamodules.samples import NuScenesSamples, collate_samples, preprocess_scene
from datamodules.spec import (
    DEFAULT_IMAGE_SIZE,
    MAX_HISTORY,
    SYNTHETIC_SCENES,
    SYNTHETIC_VAL_SCENES,
    BEVGrid,
)

# Part of the synthetic dataroot's folder name: bump it whenever the generator writes other
# files for the same seed, so an older dataroot in the cache is never taken for the current one
# (v2: the CAN bus expansion, which gives the ego's speed at a scene's first sample; v3: lanes,
# their centrelines and the lane graph in the map expansion, every other file as in v2; v4: the
# scenario world: traffic lights, stop signs, brake lamps, the synthetic expansion's labels; v5:
# the manoeuvres: overtaking, merging and give-way scenes, their tags in the labels; v7: drivers
# brake for a stop line late and at a constant deceleration, not from afar by the IDM; v8: a
# stop sign waits for priority traffic that could speed up, not only for the traffic's pace).
SYNTHETIC_FORMAT = "v9"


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

    ``batch_replays`` (an attribute, 1 by default) makes the train loader yield every batch that
    many times; the free-training schedule's LightningModule sets it (ma2t_pl.adversary.free).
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
        val_scenes: int = SYNTHETIC_VAL_SCENES,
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
        # times the train loader yields each batch: set by the free schedule's LightningModule
        self.batch_replays = 1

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
        from datamodules.synthetic.generate import generate_dataroot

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
        code = [
            Path(m.__file__) for m in (nuscenes_reader, scene_files, samples, targets, map_raster)
        ]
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
        loader.replays = self.batch_replays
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
