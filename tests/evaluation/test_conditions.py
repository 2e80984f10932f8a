"""The input conditions: another scene's cameras (camera_shuffle) and grey images."""

from __future__ import annotations

import pytest
import torch
from lightning.pytorch import Trainer
from torch import Tensor
from torch.utils.data import DataLoader

from datamodules.samples import collate_samples
from ma2t_pl.evaluation.conditions import (
    CameraShuffle,
    evaluated_indices,
    grey_images,
    shuffle_donors,
)
from ma2t_pl.evaluation.lightning_module import AttackedEvaluation
from ma2t_pl.evaluation.perturb import perturb
from ma2t_pl.evaluation.specs import AttackSettings, parse_attacks
from tests.evaluation.conftest import AnalyticModel
from tests.fake_batch import make_batch

SCENES = (3, 3, 3, 3, 5, 5, 8, 8)  # scene_index per sample, in the loader's scene order


class PlanningOnly(AnalyticModel):
    """The analytic model (its plan is linear in the pixels), judged on planning only."""

    metric_tasks = ("planning",)


def samples(history: int = 0) -> list[dict]:
    """One sample dict per entry of SCENES (the analytic model's 6 x 3 x 4 x 6 images)."""
    out = []
    for i, scene in enumerate(SCENES):
        batch = make_batch(1, image_size=(6, 4), seed=i)
        sample = {k: v[0] for k, v in batch.items()}
        sample["scene_index"] = torch.tensor(scene)
        sample["frame_index"] = torch.tensor(i - SCENES.index(scene))
        if history:
            sample["prev_img"] = torch.rand(history, *sample["img"].shape)
        out.append(sample)
    return out


def test_donors_come_from_another_scene_and_repeat_with_the_seed():
    donors = shuffle_donors(SCENES, seed=0)
    assert all(SCENES[d] != SCENES[i] for i, d in enumerate(donors))
    assert shuffle_donors(SCENES, seed=0) == donors
    assert any(shuffle_donors(SCENES, seed=s) != donors for s in range(1, 4))


def test_one_scene_is_refused_naming_the_option():
    with pytest.raises(
        ValueError, match="camera_shuffle: the evaluated val samples come from scene 3"
    ):
        shuffle_donors((3, 3, 3), seed=0)


def test_shuffled_samples_get_another_scenes_images_and_keep_everything_else():
    data = samples(history=2)
    shuffle = CameraShuffle(data, range(len(data)), seed=1)
    batch = collate_samples(data[:2])  # one scene, as the val loader's batches usually are
    out = shuffle(batch)
    for i in range(2):
        donor = [
            d for d in data if torch.equal(d["img"], out["img"][i])
        ]  # the one sample whose images these are
        assert len(donor) == 1 and int(donor[0]["scene_index"]) != int(batch["scene_index"][i])
        assert torch.equal(out["prev_img"][i], donor[0]["prev_img"])
    for key, value in batch.items():
        if key not in ("img", "prev_img"):
            assert out[key] is value, key


def test_grey_sets_every_camera_pixel_to_half():
    batch = collate_samples(samples(history=1)[:2])
    out = grey_images(batch)
    assert bool((out["img"] == 0.5).all()) and bool((out["prev_img"] == 0.5).all())
    assert out["img"].shape == batch["img"].shape
    assert out["ego_status"] is batch["ego_status"] and out["command"] is batch["command"]


def test_the_mapping_covers_only_the_evaluated_batches():
    loader = DataLoader(samples(), batch_size=2, collate_fn=collate_samples)
    assert evaluated_indices(loader, 2) == [0, 1, 2, 3]
    assert evaluated_indices(loader, float("inf")) == list(range(8))
    assert evaluated_indices(loader, 1, world_size=2) == list(range(8))  # DDP: the whole set


def validate(limit: int | float = 1.0) -> AttackedEvaluation:
    specs = parse_attacks("clean,camera_shuffle,grey")
    module = AttackedEvaluation(PlanningOnly(), specs, AttackSettings(seed=2))
    trainer = Trainer(
        accelerator="cpu",
        inference_mode=False,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=limit,
    )
    loader = DataLoader(samples(), batch_size=2, collate_fn=collate_samples)
    trainer.validate(module, dataloaders=loader, verbose=False)
    return module


def test_conditions_run_inside_validate_like_attacks():
    module = validate()
    results = module.results
    assert [(label, r["kind"]) for label, r in results.items()] == [
        ("clean", "clean"),
        ("camera_shuffle", "input"),
        ("grey", "input"),
    ]
    assert all(r["samples"] == 8 and r["damage"] is None for r in results.values())
    clean = results["clean"]["plan_l2_per_sample"]
    assert results["camera_shuffle"]["plan_l2_per_sample"] != pytest.approx(clean)
    assert results["grey"]["plan_l2_per_sample"] != pytest.approx(clean)
    # the mapping was drawn over all eight evaluated samples, not within the one-scene batches
    assert module.shuffle is not None and len(module.shuffle.donor) == 8
    for (scene, _), donor in module.shuffle.donor.items():
        assert SCENES[donor] != scene


def test_camera_shuffle_over_one_evaluated_scene_is_an_error():
    with pytest.raises(ValueError, match="camera_shuffle.*scene 3 only"):
        validate(limit=2)  # the first two batches: scene 3's four samples


def test_perturb_refuses_camera_shuffle_without_its_mapping():
    spec = parse_attacks("camera_shuffle")[0]
    batch: dict[str, Tensor] = collate_samples(samples()[:2])
    with pytest.raises(ValueError, match="camera_shuffle needs its mapping"):
        perturb(PlanningOnly(), batch, spec, AttackSettings(), 0)
