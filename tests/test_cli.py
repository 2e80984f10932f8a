"""The ``ma2t`` command end to end on a tiny dataroot: every config trains through LightningCLI."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from datamodules.spec import SAMPLES_PER_SCENE
from ma2t_pl.cli import main
from tests.untouched import untouched

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def data_args(root: Path, tmp: Path) -> list[str]:
    return [
        f"--data.dataroot={root}",
        "--data.version=v1.0-mini",
        "--data.val_scenes=1",
        "--data.batch_size=2",
        "--data.num_workers=0",
        f"--data.cache_dir={tmp / 'cache'}",
    ]


def fit_args(config: str, root: Path, tmp: Path) -> list[str]:
    return [
        "fit",
        f"--config={CONFIGS / config}",
        *data_args(root, tmp),
        "--trainer.fast_dev_run=1",
        f"--trainer.default_root_dir={tmp}",
    ]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory):
    """Run the module's commands in a fresh folder, so the configs' relative ``runs/`` land there."""
    tmp = tmp_path_factory.mktemp("cli")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp)
        yield tmp


@pytest.fixture(scope="module")
def vanilla_checkpoints(small_dataroot: Path, workdir: Path) -> dict:
    """A real (max_steps=2) vanilla run per model; the fine-tuning configs start from its
    ``runs/vanilla_<model>/checkpoints/last.ckpt``, their default ``init_checkpoint``."""
    out = {}
    for model in ("uniad_mini", "vad_mini"):
        main(
            [
                "fit",
                f"--config={CONFIGS / f'vanilla_{model}.yaml'}",
                *data_args(small_dataroot, workdir),
                "--trainer.max_steps=2",
                "--trainer.limit_val_batches=1",
            ]
        )
        out[model] = workdir / f"runs/vanilla_{model}/checkpoints/last.ckpt"
    return out


@pytest.mark.parametrize("model", ["uniad_mini", "vad_mini"])
def test_vanilla_fit_writes_a_weights_only_checkpoint(vanilla_checkpoints: dict, model: str):
    ckpt = torch.load(vanilla_checkpoints[model], weights_only=True)
    assert ckpt["global_step"] == 2
    assert any(k.startswith("model.") for k in ckpt["state_dict"])
    assert ckpt["ma2t_model_class"].endswith("UniADMini" if model == "uniad_mini" else "VADMini")


@pytest.mark.parametrize("model", ["uniad_mini", "vad_mini"])
def test_temporal_config_trains_one_step_on_three_keyframes(
    small_dataroot: Path, workdir: Path, tmp_path: Path, model: str
):
    cli = main(fit_args(f"vanilla_{model}_temporal.yaml", small_dataroot, tmp_path))
    assert cli.trainer.global_step == 1
    assert cli.model.model.temporal_fusion is not None and cli.datamodule.history == 2


# CI runs one config per training path (module-wise PGD, FGSM 50/50, image-only PGD) and both
# models; the other norms share the image-only path (tests/adversary covers each norm).
CI_FINETUNING = {("uniad_mini", "ma2t"), ("uniad_mini", "fat"), ("vad_mini", "pinf")}


@pytest.mark.parametrize(
    ("model", "method"),
    [
        (model, method) if (model, method) in CI_FINETUNING
        else pytest.param(model, method, marks=pytest.mark.slow)
        for model in ("uniad_mini", "vad_mini")
        for method in ("ma2t", "fat", "p1", "p2", "pinf")
    ],
)  # fmt: skip
def test_every_finetuning_config_runs_one_step(
    vanilla_checkpoints: dict, small_dataroot: Path, tmp_path: Path, model: str, method: str
):
    cli = main(fit_args(f"{method}_{model}.yaml", small_dataroot, tmp_path))
    assert cli.trainer.global_step == 1
    assert cli.model.adversary is not None


def test_validate_test_predict_and_print_config(
    vanilla_checkpoints: dict, small_dataroot: Path, tmp_path: Path, capsys
):
    config = f"--config={CONFIGS / 'vanilla_uniad_mini.yaml'}"
    common = [config, *data_args(small_dataroot, tmp_path), "--trainer.logger=false"]
    ckpt = f"--ckpt_path={vanilla_checkpoints['uniad_mini']}"
    cli = main(["validate", *common, ckpt])
    assert "val/plan_l2_at_avg" in cli.trainer.callback_metrics
    cli = main(["test", *common, ckpt])
    assert "test/map_iou_drivable_area" in cli.trainer.callback_metrics
    cli = main(["predict", *common, ckpt])
    with pytest.raises(SystemExit):
        main(["fit", config, "--print_config"])
    printed = capsys.readouterr().out
    assert "class_path: ma2t_pl.models.UniADMini" in printed


def test_finetuning_refuses_a_checkpoint_of_another_architecture(
    vanilla_checkpoints: dict, small_dataroot: Path, tmp_path: Path
):
    ckpt = vanilla_checkpoints["uniad_mini"]
    guard = untouched(ckpt, small_dataroot)
    with guard, pytest.raises(ValueError, match="UniADMini.*VADMini|VADMini.*UniADMini"):
        main(
            [
                *fit_args("ma2t_vad_mini.yaml", small_dataroot, tmp_path),
                f"--model.init_checkpoint={ckpt}",
            ]
        )


def test_unknown_injection_point_is_named_at_startup(
    vanilla_checkpoints: dict, small_dataroot: Path, tmp_path: Path
):
    ckpt = vanilla_checkpoints["uniad_mini"]
    guard = untouched(ckpt, small_dataroot)
    with guard, pytest.raises(ValueError, match="no injection point 'tracks'"):
        main(
            [
                *fit_args("pinf_uniad_mini.yaml", small_dataroot, tmp_path),
                f"--model.init_checkpoint={ckpt}",
                "--model.adversary.points={'tracks': {'norm': 'linf', 'eps': 0.1}}",
            ]
        )


def test_data_generate_and_preview_commands(small_dataroot: Path, tmp_path: Path):
    out = tmp_path / "gen"
    main(["data", "generate", f"--out={out}", "--scenes=1", "--seed=3", "--image-size", "32", "18"])
    assert (out / "v1.0-trainval" / "sample.json").is_file()
    assert len(list((out / "samples" / "CAM_FRONT").glob("*.jpg"))) == SAMPLES_PER_SCENE
    png = tmp_path / "preview.png"
    main(["data", "preview", f"--dataroot={small_dataroot}", "--version=v1.0-mini", f"--out={png}"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unknown_command_names_the_choices():
    with pytest.raises(SystemExit, match="unknown command 'trian'.*fit"):
        main(["trian"])
