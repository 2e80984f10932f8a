"""The evaluation loop: attack lists, per-attack metrics inside Trainer.validate, determinism."""

from __future__ import annotations

import pytest
import torch
from lightning.pytorch import Trainer
from torch.utils.data import DataLoader

from ma2t_pl.evaluation.lightning_module import AttackedEvaluation
from ma2t_pl.evaluation.naming import run_name, unique_names
from ma2t_pl.evaluation.perturb import batch_seed
from ma2t_pl.evaluation.specs import AttackSettings, image_attack_kwargs, parse_attacks
from ma2t_pl.evaluation.trainer import EvaluationRun
from tests.evaluation.conftest import AnalyticModel
from tests.fake_batch import make_batch

PLANNING_KEYS = {
    "plan_l2_at_1s", "plan_l2_at_2s", "plan_l2_at_3s", "plan_l2_at_avg",
    "plan_col_at_1s", "plan_col_at_2s", "plan_col_at_3s", "plan_col_at_avg",
}  # fmt: skip


class PlanningOnly(AnalyticModel):
    """The analytic model judged on planning only (it predicts nothing else)."""

    metric_tasks = ("planning",)


def loader(seeds=(0, 1)) -> DataLoader:
    batches = [make_batch(2, image_size=(6, 4), seed=s) for s in seeds]
    for k, b in enumerate(batches):
        b["frame_index"] = b["frame_index"] + 2 * k
    return DataLoader(batches, batch_size=None)


SPECS = parse_attacks("clean,fgsm,pgd_linf", "module_wise", "contrast:2-3")
SETTINGS = AttackSettings(steps=2, restarts=1, seed=3)


def validate(inference_mode: bool = False) -> AttackedEvaluation:
    module = AttackedEvaluation(PlanningOnly(), SPECS, SETTINGS)
    trainer = Trainer(
        accelerator="cpu",
        inference_mode=inference_mode,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.validate(module, dataloaders=loader(), verbose=False)
    return module


def test_attack_lists_parse_into_labelled_specs():
    assert [(s.label, s.kind, s.name, s.severity) for s in SPECS] == [
        ("clean", "clean", "", 0),
        ("fgsm", "image", "fgsm", 0),
        ("pgd_linf", "image", "pgd_linf", 0),
        ("module_wise", "adaptive", "module_wise", 0),
        ("contrast:2", "corruption", "contrast", 2),
        ("contrast:3", "corruption", "contrast", 3),
    ]
    assert [s.label for s in parse_attacks("", corruptions="snow")] == [
        f"snow:{k}" for k in range(1, 6)
    ]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("clean,pgd",), "unknown attack 'pgd'"),
        (("clean", "module"), "unknown adaptive attack 'module'"),
        (("clean", "", "fog:1"), "unknown corruption 'fog'"),
        (("clean", "", "snow:0-6"), "severities 'N' or 'N-M' within 1-5"),
        (("fgsm,fgsm",), r"\['fgsm'\] more than once"),
        (("",), "attack list is empty"),
    ],
)
def test_bad_attack_lists_are_named(args, message):
    with pytest.raises(ValueError, match=message):
        parse_attacks(*args)


def test_attack_options_go_only_where_they_apply():
    s = AttackSettings(steps=2, restarts=3, square_queries=7, objective="plan", seed=1)
    assert image_attack_kwargs("fgsm", s, 9) == {"seed": 9, "objective": "plan", "restarts": 3}
    # APGD keeps its own iteration count unless --apgd-steps gives one
    assert image_attack_kwargs("apgd_total", s, 9) == {"seed": 9, "restarts": 3}
    with_apgd = AttackSettings(apgd_steps=20)
    assert image_attack_kwargs("apgd_plan", with_apgd, 9) == {"seed": 9, "steps": 20}
    assert image_attack_kwargs("square", s, 9)["steps"] == 7
    assert image_attack_kwargs("autoattack", s, 9)["square_queries"] == 7
    assert image_attack_kwargs("mifgsm", s, 9)["steps"] == 2 and "step_rule" not in (
        image_attack_kwargs("mifgsm", s, 9)
    )
    with pytest.raises(ValueError, match="steps must be an integer >= 1"):
        AttackSettings(steps=0)


def test_the_protocol_sets_pgds_step_rule_and_k_and_says_so():
    madry, paper = AttackSettings(), AttackSettings(protocol="paper")
    for name in ("pgd_linf", "pgd_l2", "pgd_l1", "autoattack"):
        assert image_attack_kwargs(name, madry, 0)["step_rule"] == "madry"
        assert image_attack_kwargs(name, madry, 0)["steps"] == 10
        assert image_attack_kwargs(name, paper, 0)["step_rule"] == "paper"
        assert image_attack_kwargs(name, paper, 0)["steps"] == 5
    assert image_attack_kwargs("pgd_linf", AttackSettings(steps=7), 0)["steps"] == 7
    assert "Madry et al.'s PGD steps of 2.5 eps / K, K = 10" in madry.describe()["description"]
    assert "the MA2T paper's PGD steps of eps / K, K = 5" in paper.describe()["description"]
    assert madry.describe()["apgd_steps"] == 100
    with pytest.raises(ValueError, match="step rule must be one of madry, paper"):
        AttackSettings(protocol="fast")


def test_batch_seed_follows_the_first_sample_not_the_batch_position():
    batch = {"scene_index": torch.tensor([2, 2]), "frame_index": torch.tensor([5, 6])}
    assert batch_seed(1, batch, 0) == batch_seed(1, batch, 7) == 1_000_003 + 2 * 10_007 + 5


def test_attacks_inside_validate_need_inference_mode_off():
    with pytest.raises(RuntimeError, match=r"Trainer\(inference_mode=False\)"):
        validate(inference_mode=True)


def test_validate_gives_every_metric_per_attack_and_repeats_exactly():
    results = validate().results
    assert list(results) == [s.label for s in SPECS]
    for label, entry in results.items():
        assert set(entry["metrics"]) >= PLANNING_KEYS, label
        assert entry["samples"] == 4 and len(entry["plan_l2_per_sample"]) == 4
    clean = results["clean"]
    assert clean["damage"] is None  # clean and corruptions maximise nothing
    for label in ("fgsm", "pgd_linf", "module_wise"):
        assert results[label]["damage"] >= results[label]["clean_damage"]
    # a white-box attack raises the planning error of this (linear) planner over clean
    assert results["pgd_linf"]["metrics"]["plan_l2_at_1s"] > clean["metrics"]["plan_l2_at_1s"]
    again = validate().results
    for label in results:
        assert again[label]["metrics"] == results[label]["metrics"], label
        assert again[label]["plan_l2_per_sample"] == results[label]["plan_l2_per_sample"]


def test_evaluation_run_builds_a_trainer_with_inference_mode_off():
    trainer = EvaluationRun(limit_batches=3, accelerator="cpu", progress=False).trainer()
    assert trainer.validate_loop.inference_mode is False
    assert trainer.limit_val_batches == 3


def test_run_names_come_from_the_run_folder(tmp_path):
    paths = [
        tmp_path / "runs/ma2t_uniad_mini/checkpoints/last.ckpt",
        tmp_path / "runs/ma2t_uniad_mini/checkpoints/best.ckpt",
        tmp_path / "other.ckpt",
    ]
    assert run_name(paths[0]) == "ma2t_uniad_mini"
    assert unique_names(paths) == ["ma2t_uniad_mini", "ma2t_uniad_mini-2", "other"]
