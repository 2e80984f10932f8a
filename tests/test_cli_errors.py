"""Errors of user input print one line and exit 2, bugs keep their traceback; ``ma2t --help``.

Issue 24 items 3 and 5: through the real entry points (``console_main`` in process, and
``python -m ma2t_pl`` in a subprocess for the exit status, ``MA2T_DEBUG`` and the help's stderr).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import lightning.pytorch  # noqa: F401
import pytest

from datamodules import cache
from ma2t_pl import cli
from ma2t_pl.cli import console_main, main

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


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(root)).encode() + path.read_bytes())
    return h.hexdigest()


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
    err = _one_line_error([*args, *data_args(small_dataroot, workdir)], capsys)
    assert message in err
    assert "--debug" in err and cli.DEBUG_ENV in err  # how to see more


def test_a_missing_table_is_one_message_and_the_dataroot_is_untouched(
    small_dataroot: Path, workdir: Path, capsys
):
    root = Path(shutil.copytree(small_dataroot, workdir / "root"))
    (root / "v1.0-mini" / "sample.json").unlink()
    before = _digest(root)
    args = ["fit", f"--config={CONFIGS / 'vanilla_uniad_mini.yaml'}", *data_args(root, workdir)]
    err = _one_line_error(args, capsys)
    assert f"ma2t: error: missing nuScenes table '{root / 'v1.0-mini' / 'sample.json'}'" in err
    assert _digest(root) == before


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
