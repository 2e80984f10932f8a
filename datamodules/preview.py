"""Draw one sample's six camera images and its BEV targets into a PNG, to eyeball a dataroot.

Cameras in the nuScenes layout (front row FL, F, FR; back row BL, B, BR) on the left; on the right
the BEV grid with forward up: drivable area, dividers, ped crossings, current and future
occupancy, boxes with heading ticks, agent futures, the ego plan and the planning command.
Run ``python -m datamodules.preview DATAROOT INDEX OUT.png`` (``--version``).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image, ImageDraw

from datamodules.spec import CAMERA_NAMES, COMMAND_NAMES, MAP_CLASSES, BEVGrid

_LAYOUT = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)
_MAP_COLOURS = {
    "drivable_area": (70, 70, 80),
    "lane_divider": (230, 200, 40),
    "ped_crossing": (200, 200, 220),
}


def _camera_grid(img: np.ndarray, cell_width: int) -> Image.Image:
    """[N, 3, H, W] in [0, 1] -> one picture, two rows of three."""
    h, w = img.shape[2:]
    cell_height = round(cell_width * h / w)
    out = Image.new("RGB", (3 * cell_width, 2 * cell_height))
    draw = ImageDraw.Draw(out)
    for r, row in enumerate(_LAYOUT):
        for c, name in enumerate(row):
            pixels = (img[CAMERA_NAMES.index(name)].transpose(1, 2, 0) * 255).astype(np.uint8)
            tile = Image.fromarray(pixels).resize((cell_width, cell_height), Image.BILINEAR)
            out.paste(tile, (c * cell_width, r * cell_height))
            draw.text((c * cell_width + 3, r * cell_height + 2), name, fill=(255, 255, 0))
    return out


def _bev(sample: Mapping[str, np.ndarray], grid: BEVGrid, scale: int) -> Image.Image:
    hb, wb = grid.shape
    rgb = np.full((hb, wb, 3), 20, np.uint8)
    for k, name in enumerate(MAP_CLASSES):
        rgb[sample["map_masks"][k] > 0] = _MAP_COLOURS[name]
    occ = sample["occ_future"]
    for k in range(len(occ) - 1, -1, -1):  # the current frame drawn last, brightest
        rgb[occ[k] > 0] = (255 - 35 * k, 40, 40)
    out = Image.fromarray(rgb[::-1]).resize((wb * scale, hb * scale), Image.NEAREST)
    draw = ImageDraw.Draw(out)

    def px(x: float, y: float) -> tuple[float, float]:
        return (
            (x - grid.x_min) / grid.resolution * scale,
            (grid.y_max - y) / grid.resolution * scale,
        )

    for a in np.flatnonzero(sample["agent_mask"]):
        x, y, _, w, length, _, yaw = sample["gt_boxes"][a][:7]
        c, s = np.cos(yaw), np.sin(yaw)
        corners = [(x + c * dl - s * dw, y + s * dl + c * dw)
                   for dl, dw in ((length / 2, w / 2), (length / 2, -w / 2),
                                  (-length / 2, -w / 2), (-length / 2, w / 2))]  # fmt: skip
        draw.polygon([px(*p) for p in corners], outline=(60, 255, 60))
        draw.line([px(x, y), px(x + c * length / 2, y + s * length / 2)], fill=(60, 255, 60))
        valid = sample["agent_fut_mask"][a] > 0
        future = [px(x, y)] + [px(*p) for p in sample["agent_fut_traj"][a][valid]]
        if len(future) > 1:
            draw.line(future, fill=(60, 220, 255), width=1)
    ego = [px(0.0, 0.0)] + [px(*p) for p in sample["ego_fut_traj"][sample["ego_fut_mask"] > 0]]
    if len(ego) > 1:
        draw.line(ego, fill=(80, 120, 255), width=2)
    for p in ego:
        draw.ellipse([p[0] - 2, p[1] - 2, p[0] + 2, p[1] + 2], fill=(80, 120, 255))
    draw.text((4, 4), f"command: {COMMAND_NAMES[int(sample['command'])]}", fill=(255, 255, 255))
    return out


def _numpy(sample: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else v
            for k, v in sample.items()}  # fmt: skip


def render_preview(
    source: str | Path | Any,
    index: int,
    out_png: str | Path,
    grid: BEVGrid | None = None,
    version: str = "v1.0-trainval",
) -> Path:
    """Write the preview of sample ``index`` of a dataroot, a NuScenesDataModule or one sample.

    A dataroot is indexed over all its samples in scene order, a datamodule over its train then
    val samples; a sample dict (one
    dataset item, no batch axis) is drawn as given and needs ``grid`` if not the default one.
    """
    from datamodules import cache
    from datamodules.datamodule import NuScenesDataModule
    from datamodules.samples import NuScenesSamples

    if isinstance(source, (str, Path)):
        dm = NuScenesDataModule(str(source), version, num_workers=0, generate_if_missing=False)
        folder = dm.build_cache()
        scenes = cache.read_manifest(folder)["scenes"]  # every scene: a preview needs no split
        samples = NuScenesSamples(folder, scenes, dm.grid)
        if not 0 <= index < len(samples):
            raise IndexError(f"sample index {index} is outside 0..{len(samples) - 1} of {source}")
        grid, sample = dm.grid, samples[index]
    elif isinstance(source, NuScenesDataModule):
        if source.train_set is None:
            source.setup("fit")
        grid = source.grid
        n_train = len(source.train_set)
        sample = source.train_set[index] if index < n_train else source.val_set[index - n_train]
    else:
        sample = source
    grid = grid or BEVGrid()
    sample = _numpy(sample)
    cams = _camera_grid(sample["img"], 256)
    bev = _bev(sample, grid, max(1, round(cams.height / grid.height)))
    canvas = Image.new("RGB", (cams.width + bev.width, max(cams.height, bev.height)), (0, 0, 0))
    canvas.paste(cams, (0, 0))
    canvas.paste(bev, (cams.width, 0))
    ImageDraw.Draw(canvas).text(
        (4, canvas.height - 12),
        f"{sample['sample_token']}  scene {int(sample['scene_index'])} "
        f"frame {int(sample['frame_index'])}",
        fill=(200, 200, 200),
    )
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(out)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataroot")
    parser.add_argument("index", type=int)
    parser.add_argument("out_png")
    parser.add_argument("--version", default="v1.0-trainval")
    args = parser.parse_args(argv)
    print(render_preview(args.dataroot, args.index, args.out_png, version=args.version))


if __name__ == "__main__":
    main()
