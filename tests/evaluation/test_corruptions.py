"""Natural corruptions: range, determinism, severity order, the batch transform."""

from __future__ import annotations

import pytest
import torch

from ma2t_pl.evaluation import CORRUPTIONS, CorruptImages, corrupt


@pytest.fixture(scope="module")
def img() -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return 0.2 + 0.6 * torch.rand(1, 6, 3, 72, 128, generator=g)


def _correlation(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.flatten() - a.mean(), b.flatten() - b.mean()
    return float(a @ b / (a.norm() * b.norm()))


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_corruption_stays_in_range_and_is_deterministic(name, img):
    out = corrupt(img, name, 3, seed=7)
    assert out.shape == img.shape and out.min() >= 0 and out.max() <= 1
    torch.testing.assert_close(out, corrupt(img, name, 3, seed=7))
    assert (out - img).abs().mean() > 0.01
    if name != "contrast":  # contrast draws nothing
        assert not torch.equal(out, corrupt(img, name, 3, seed=8))


@pytest.mark.parametrize("name", ["contrast", "gaussian_noise", "shot_noise"])
def test_mean_absolute_change_grows_with_severity(name, img):
    change = [float((corrupt(img, name, s, seed=1) - img).abs().mean()) for s in range(1, 6)]
    assert change == sorted(change) and len(set(change)) == 5


@pytest.mark.parametrize("name", ["frost", "snow", "gaussian_noise", "shot_noise"])
def test_correlation_with_the_clean_image_falls_with_severity(name, img):
    # Frost and snow blend the image with a bright layer: ImageNet-C's frost 3 -> 4 only lowers the
    # image weight (0.7 -> 0.65), which *shrinks* the absolute change where frost dominates, so
    # the severity order shows in how much of the clean image survives, not in |change|.
    corr = [_correlation(corrupt(img, name, s, seed=1), img) for s in range(1, 6)]
    assert corr == sorted(corr, reverse=True) and len(set(corr)) == 5


def test_spatter_drops_grow_within_water_and_within_mud(img):
    changed = [
        float(((corrupt(img, "spatter", s, seed=1) - img).abs() > 1e-3).float().mean())
        for s in range(1, 6)
    ]
    assert changed[0] < changed[1] < changed[2]
    assert changed[3] < changed[4]


def test_contrast_matches_the_formula(img):
    mean = img.mean(dim=(2, 3, 4), keepdim=True)
    torch.testing.assert_close(corrupt(img, "contrast", 5), (img - mean) * 0.05 + mean)


def test_batch_transform_does_not_depend_on_batching(img):
    batch = {
        "img": img.expand(3, -1, -1, -1, -1).clone(),
        "scene_index": torch.tensor([0, 0, 1]),
        "frame_index": torch.tensor([4, 5, 4]),
        "command": torch.tensor([0, 1, 2]),
    }
    transform = CorruptImages("snow", 2, seed=3)
    whole = transform(batch)
    part = transform({k: v[1:] for k, v in batch.items()})
    torch.testing.assert_close(whole["img"][1:], part["img"])
    assert not torch.equal(whole["img"][0], whole["img"][1])
    assert whole["command"] is batch["command"]


def test_bad_corruption_requests_are_refused(img):
    with pytest.raises(ValueError, match="unknown corruption 'fog'"):
        corrupt(img, "fog", 1)
    with pytest.raises(ValueError, match="severity must be one of 1-5"):
        CorruptImages("snow", 6)
