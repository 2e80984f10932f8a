"""Errors of user input print one line and exit 2, bugs keep their traceback; ``ma2t --help``.

Issue 24 items 3 and 5: through the real entry points (``console_main`` in process, and
``python -m ma2t_pl`` in a subprocess for the exit status, ``MA2T_DEBUG`` and the help's stderr).
Every bad-input case checks that the dataroot and checkpoints it hands the program come back
unchanged (``tests.untouched``).
"""

from __future__ import annotations

import os
import pickle
import shutil
import subprocess
import sys
from argparse import Namespace
from pathlib import Path

import lightning.pytorch  # noqa: F401
import pytest
import torch

from datamodules import cache
from ma2t_pl import cli
from ma2t_pl.cli import console_main, main
from tests.untouched import untouched

# (lightning.pytorch is imported above, not first in a test: its log handler keeps the sys.stderr
# of its import, and a test's capsys stream is closed after that test.)
REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"


def data_args(root: Path, tmp: Path) -> list[str]:
    return [
        f"--data.dataroot={root}",
        "--data.version=v1.0-mini",
        "--data.val_scenes=1",
        "--data.batch_size=2",
        "--data.num_workers=0",
        f"--data.cache_dir={tmp / 'cache'}",
        "--trainer.fast_dev_run=1",
        f"--trainer.default_root_dir={tmp}",
    ]


@pytest.fixture
def workdir(tmp_path: Path, monkeypatch) -> Path:
    """A fresh folder as cwd: the configs' relative runs/ (and init_checkpoint) point there."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    return tmp_path


def _one_line_error(args: list[str], capsys) -> str:
    assert console_main(args) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


NO_CHECKPOINT = "runs/vanilla_uniad_mini/checkpoints/last.ckpt does not exist"
CASES = {
    "missing init checkpoint": (
        ["fit", f"--config={CONFIGS / 'pinf_uniad_mini.yaml'}"],
        f"ma2t: error: checkpoint {NO_CHECKPOINT}",
    ),
    "missing --ckpt_path": (
        ["validate", f"--config={CONFIGS / 'vanilla_uniad_mini.yaml'}", "--ckpt_path=nope.ckpt"],
        "ma2t: error: --ckpt_path nope.ckpt: no such checkpoint file",
    ),
    "bad budget": (
        [
            "fit",
            f"--config={CONFIGS / 'pinf_uniad_mini.yaml'}",
            "--model.init_checkpoint=null",
            "--model.adversary.points={'img': {'norm': 'linf', 'eps': -1}}",
        ],
        "ma2t: error: PointBudget.eps must be a finite number > 0, got -1.0",
    ),
    "unknown injection point": (
        [
            "fit",
            f"--config={CONFIGS / 'pinf_uniad_mini.yaml'}",
            "--model.init_checkpoint=null",
            "--model.adversary.points={'tracks': {'norm': 'linf', 'eps': 0.1}}",
        ],
        "UniADMini has no injection point 'tracks'; known: img, track_motion",
    ),
}


@pytest.mark.parametrize("case", CASES)
def test_user_errors_print_one_message_without_traceback(
    small_dataroot: Path, workdir: Path, capsys, case: str
):
    args, message = CASES[case]
    with untouched(small_dataroot):
        err = _one_line_error([*args, *data_args(small_dataroot, workdir)], capsys)
    assert message in err
    assert "--debug" in err and cli.DEBUG_ENV in err  # how to see more


def test_a_missing_table_is_one_message_and_the_dataroot_is_untouched(
    small_dataroot: Path, workdir: Path, capsys
):
    root = Path(shutil.copytree(small_dataroot, workdir / "root"))
    (root / "v1.0-mini" / "sample.json").unlink()
    args = ["fit", f"--config={CONFIGS / 'vanilla_uniad_mini.yaml'}", *data_args(root, workdir)]
    with untouched(root):
        err = _one_line_error(args, capsys)
    assert f"ma2t: error: missing nuScenes table '{root / 'v1.0-mini' / 'sample.json'}'" in err


def test_a_truncated_camera_image_is_one_message_naming_it(
    small_dataroot: Path, workdir: Path, capsys
):
    root = Path(shutil.copytree(small_dataroot, workdir / "root"))
    image = sorted((root / "samples" / "CAM_FRONT_LEFT").glob("*.jpg"))[2]
    image.write_bytes(image.read_bytes()[:100])
    args = ["fit", f"--config={CONFIGS / 'vanilla_uniad_mini.yaml'}", *data_args(root, workdir)]
    with untouched(root):
        err = _one_line_error(args, capsys)
    errors = [line for line in err.splitlines() if line.startswith("ma2t: error: ")]
    assert len(errors) == 1 and f"samples/CAM_FRONT_LEFT/{image.name}" in errors[0], err
    assert not list(workdir.glob("**/*.ckpt"))


class _Unsafe:
    """An object ``torch.load(weights_only=True)`` refuses to unpickle."""


def _bad_checkpoints(folder: Path) -> dict[str, Path]:
    """A truncated checkpoint, a file that is no checkpoint, one holding a pickled object."""
    folder.mkdir(parents=True, exist_ok=True)
    good = folder / "good.ckpt"
    torch.save({"state_dict": {"model.w": torch.zeros(64, 64)}, "global_step": 3}, good)
    files = {
        "truncated": folder / "truncated.ckpt",
        "not a checkpoint": folder / "notes.ckpt",
        "pickled object": folder / "pickled.ckpt",
    }
    files["truncated"].write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    files["not a checkpoint"].write_text("epoch 3, loss 0.5\n")
    torch.save({"state_dict": {}, "args": Namespace(x=_Unsafe())}, files["pickled object"])
    good.unlink()
    return files


UNREADABLE = "cannot be read: truncated, corrupt or not a PyTorch checkpoint"
CKPT_MESSAGES = {
    "truncated": UNREADABLE,
    "not a checkpoint": UNREADABLE,
    "pickled object": "holds pickled objects, which weights_only=True does not load",
}
# (command, config, how the file is handed): Lightning reads --ckpt_path FILE itself first
# (LightningCLI, for hyperparameters), "last" only in the trainer; init_checkpoint in the model
CKPT_USES = {
    "fit --ckpt_path FILE": ("fit", "ma2t_uniad_mini.yaml", "--ckpt_path={ckpt}"),
    "validate --ckpt_path FILE": ("validate", "vanilla_uniad_mini.yaml", "--ckpt_path={ckpt}"),
    "fit --ckpt_path last": ("fit", "vanilla_uniad_mini.yaml", "--ckpt_path=last"),
    "fit --model.init_checkpoint": (
        "fit", "ma2t_uniad_mini.yaml", "--model.init_checkpoint={ckpt}"
    ),
}  # fmt: skip


@pytest.mark.parametrize("damage", CKPT_MESSAGES)
@pytest.mark.parametrize("use", CKPT_USES)
def test_a_bad_checkpoint_is_one_message_naming_it_and_is_kept(
    small_dataroot: Path, workdir: Path, capsys, damage: str, use: str
):
    command, config, handed = CKPT_USES[use]
    folder = workdir / "runs" / "vanilla_uniad_mini" / "checkpoints"
    ckpt = _bad_checkpoints(folder)[damage]
    if handed == "--ckpt_path=last":  # the file Lightning resolves "last" to
        ckpt = ckpt.rename(folder / "last.ckpt")
    args = [command, f"--config={CONFIGS / config}", handed.format(ckpt=ckpt)]
    if command == "fit":
        args.append("--model.init_checkpoint=null" if "init" not in use else "")
    args = [a for a in args if a]
    with untouched(small_dataroot, folder):
        err = _one_line_error([*args, *data_args(small_dataroot, workdir)], capsys)
    assert f"ma2t: error: checkpoint {ckpt} {CKPT_MESSAGES[damage]}" in err, err


def test_evaluate_names_a_truncated_checkpoint_and_keeps_it(
    small_dataroot: Path, workdir: Path, capsys
):
    ckpt = _bad_checkpoints(workdir / "ckpts")["truncated"]
    args = [
        "evaluate", f"--ckpt={ckpt}", "--model=uniad_mini", f"--out={workdir / 'eval'}",
        f"--dataroot={small_dataroot}", "--version=v1.0-mini", "--val-scenes=1",
        "--num-workers=0", f"--cache-dir={workdir / 'cache'}", "--attacks=clean", "--no-progress",
    ]  # fmt: skip
    with untouched(small_dataroot, ckpt):
        err = _one_line_error(args, capsys)
    assert f"ma2t: error: checkpoint {ckpt} {UNREADABLE}" in err


def test_the_unsafe_pickle_check_is_torchs_own():
    # the "pickled object" case must really be refused by weights_only, not merely unreadable
    buffer = __import__("io").BytesIO()
    torch.save({"args": Namespace(x=_Unsafe())}, buffer)
    buffer.seek(0)
    with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
        torch.load(buffer, weights_only=True)


def test_debug_flag_raises_with_the_traceback(small_dataroot: Path, workdir: Path):
    args, _ = CASES["missing init checkpoint"]
    with pytest.raises(FileNotFoundError, match=NO_CHECKPOINT):
        console_main([*args, *data_args(small_dataroot, workdir), "--debug"])


def test_bugs_keep_their_traceback(workdir: Path, monkeypatch):
    # FileNotFoundError is a user error type, but here Python raises it inside our code (open()
    # of a path the code made), not a `raise` of a check: a bug, so it propagates
    def buggy(args: list[str]) -> None:
        cache.files_digest([workdir / "no-such-file"], workdir)

    monkeypatch.setitem(cli.COMMANDS, "data", buggy)
    with pytest.raises(FileNotFoundError):
        console_main(["data"])
    monkeypatch.setitem(cli.COMMANDS, "data", lambda args: int("x"))  # raised outside the project
    with pytest.raises(ValueError, match="invalid literal"):
        console_main(["data"])


def _run(args: list[str], cwd: Path, **env: str) -> subprocess.CompletedProcess:
    environ = {k: v for k, v in os.environ.items() if k != cli.DEBUG_ENV}
    environ.update(OMP_NUM_THREADS="1", **env)
    return subprocess.run(
        [sys.executable, "-m", "ma2t_pl", *args],
        cwd=cwd,
        env=environ,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.parametrize("debug", [False, True])
def test_the_console_entry_exit_status_and_ma2t_debug(
    small_dataroot: Path, tmp_path: Path, debug: bool
):
    args, message = CASES["missing init checkpoint"]
    env = {cli.DEBUG_ENV: "1"} if debug else {}
    done = _run([*args, *data_args(small_dataroot, tmp_path)], tmp_path, **env)
    assert NO_CHECKPOINT in done.stderr
    if debug:
        assert done.returncode == 1 and "Traceback (most recent call last)" in done.stderr
        assert 'raise FileNotFoundError(f"checkpoint {path} does not exist")' in done.stderr
    else:
        assert done.returncode == 2 and "Traceback" not in done.stderr
        assert message in done.stderr


def test_help_lists_every_command_one_line_each_and_warns_nothing(tmp_path: Path):
    assert set(cli.SUBCOMMANDS) == {*cli.LIGHTNING_COMMANDS, *cli.COMMANDS}
    done = _run(["--help"], tmp_path)
    assert done.returncode == 0 and done.stderr == ""
    lines = done.stdout.splitlines()
    width = max(len(name) for name in cli.SUBCOMMANDS) + 2
    for name, line in cli.SUBCOMMANDS.items():
        assert f"  {name:<{width}}{line}" in lines
    assert cli.DEBUG_ENV in done.stdout


@pytest.mark.filterwarnings("error:LightningCLI's args parameter")
def test_lightning_commands_print_no_args_warning(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["fit", "--help"])  # sys.argv is pytest's, so Lightning would warn here
    assert stop.value.code == 0
    assert "--trainer" in capsys.readouterr().out


def test_no_command_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as stop:
        main([])
    assert stop.value.code == 2
    assert "ma2t --help lists them" in capsys.readouterr().err
