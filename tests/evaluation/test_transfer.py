"""Transfer storage: exactly the stored perturbation reaches the target, as plain .npy files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ma2t_pl.evaluation.attacks import ATTACKS
from ma2t_pl.evaluation.perturb import perturb
from ma2t_pl.evaluation.specs import AttackSettings, AttackSpec
from ma2t_pl.evaluation.transfer import PerturbationStore, strongest


def test_round_trip_applies_the_stored_perturbation_bitwise(
    analytic_model, analytic_batch, tmp_path: Path
):
    adv = ATTACKS["pgd_linf"](analytic_model, analytic_batch, steps=2, restarts=1).adv_img
    store = PerturbationStore(tmp_path / "src" / "pgd_linf")
    store.save_batch(analytic_batch, adv)
    clean = analytic_batch["img"]
    for i, token in enumerate(analytic_batch["sample_token"]):
        raw = np.load(tmp_path / "src" / "pgd_linf" / f"{token}.npy", allow_pickle=False)
        assert raw.dtype == np.float32
        assert torch.equal(torch.from_numpy(raw), adv[i] - clean[i])
    spec = AttackSpec("pgd_linf", "transfer", "pgd_linf", store=store.folder)
    seen = perturb(analytic_model, analytic_batch, spec, AttackSettings(), seed=0).batch["img"]
    stored = torch.stack([store.load(t) for t in analytic_batch["sample_token"]])
    assert torch.equal(seen, clean + stored)
    assert torch.equal(stored, adv - clean)
    assert (seen - adv).abs().max() <= 1e-6  # the target sees the source's adversarial images


def test_bad_tokens_shapes_and_missing_files_are_named(analytic_batch, tmp_path: Path):
    store = PerturbationStore(tmp_path)
    with pytest.raises(ValueError, match="not a plain name"):
        store.save("../escape", torch.zeros(1))
    with pytest.raises(FileNotFoundError, match="no stored perturbation .*s0.npy"):
        store.apply(analytic_batch)
    for token in analytic_batch["sample_token"]:
        store.save(token, torch.zeros(3, 3))
    with pytest.raises(ValueError, match=r"has shape \(3, 3\).*another image size"):
        store.apply(analytic_batch)


def test_strongest_is_the_attack_with_the_highest_planning_error():
    results = {
        "fgsm": {"metrics": {"plan_l2_at_avg": 1.5}},
        "pgd_linf": {"metrics": {"plan_l2_at_avg": 2.5}},
        "pgd_l2": {"metrics": {"plan_l2_at_avg": None}},
    }
    assert strongest(results) == "pgd_linf"
    with pytest.raises(ValueError, match="no transfer results"):
        strongest({})
