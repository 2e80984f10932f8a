"""``ma2t closed-loop``: the expert and the constant-velocity planner on the two smoke routes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ma2t_pl.cli import console_main, main
from ma2t_pl.closed_loop.scoring import results_from_json


def test_the_cli_runs_the_expert_and_cv_and_writes_the_same_json_twice(tmp_path: Path, capsys):
    args = ["closed-loop", "--policy", "expert", "cv", "--routes", "smoke", "--no-progress"]
    document = main([*args, "--workers", "2", "--out", str(tmp_path / "a"), "--gif", "10010026"])
    assert set(document["rows"]) == {"expert", "cv"}
    expert = document["rows"]["expert"]["summary"]
    assert expert["driving_score"] == 100.0 and expert["success_rate"] == 1.0
    table = (tmp_path / "a" / "table.md").read_text()
    header = table.splitlines()[0]
    for column in ("Driving Score", "Success Rate (%)", "Merging", "Overtaking",
                   "Emergency Brake", "Give Way", "Traffic Sign", "Mean"):  # fmt: skip
        assert column in header
    assert "| expert | 100.00 | 100.00 | no routes | no routes |" in table
    assert (tmp_path / "a" / "expert_10010026.gif").stat().st_size > 1000
    assert (tmp_path / "a" / "cv_10010026.gif").is_file()
    # again, one worker: byte for byte the same results
    main([*args, "--workers", "1", "--out", str(tmp_path / "b")])
    first = (tmp_path / "a" / "results.json").read_text()
    assert first == (tmp_path / "b" / "results.json").read_text()
    saved = json.loads(first)
    assert [r["route_id"] for r in saved["routes"]] == ["10010026", "10010075"]
    assert "wall_s" in json.loads((tmp_path / "a" / "timing.json").read_text())
    rows = results_from_json((tmp_path / "a" / "rows" / "cv.json").read_text())
    assert [r.to_dict() for r in rows] == saved["rows"]["cv"]["results"]
    assert "Driving Score" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--out", "x"], "give --ckpt CKPT and/or --policy"),
        (["--policy", "cv", "--routes", "nope", "--out", "x"], "unknown route or route set 'nope'"),
        (["--policy", "cv", "--workers", "0", "--out", "x"], "must be an integer >= 1"),
        (["--policy", "tesla", "--out", "x"], "invalid choice: 'tesla'"),
        (["--ckpt", "missing.ckpt", "--out", "x"], "no such checkpoint file"),
        (["--policy", "cv", "--gif", "10010000", "--routes", "smoke", "--out", "x"], "not one of"),
        (["--policy", "cv", "--blind-planner", "b.pt", "--out", "x"], "is for --policy blind"),
    ],
)
def test_bad_options_are_one_clear_line(tmp_path: Path, capsys, args, message, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as stop:
        console_main(["closed-loop", *args])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_a_checkpoint_and_the_blind_planner_drive_a_route(tmp_path: Path):
    import torch
    import yaml

    from ma2t_pl.baselines import BlindPlanner
    from ma2t_pl.checkpoints import MODEL_CLASS_KEY, class_path
    from ma2t_pl.closed_loop.policies import save_blind_planner
    from ma2t_pl.models import UniADMini

    torch.manual_seed(0)
    tiny = {"dim": 16, "bev_size": [8, 8], "num_queries": 8, "num_map_queries": 4}
    model = UniADMini(**tiny)
    ckpt = tmp_path / "tiny.ckpt"
    state = {f"model.{k}": v for k, v in model.state_dict().items()}
    torch.save({"state_dict": state, MODEL_CLASS_KEY: class_path(model)}, ckpt)
    config = tmp_path / "tiny.yaml"
    section = {"class_path": "ma2t_pl.models.UniADMini", "init_args": tiny}
    config.write_text(yaml.safe_dump({"model": {"model": section}}))
    planner = BlindPlanner(4)
    planner.status_mean, planner.status_std = torch.zeros(4), torch.ones(4)
    save_blind_planner(planner, tmp_path / "blind.pt", steps=1)
    threads = torch.get_num_threads()
    args = ["closed-loop", "--ckpt", str(ckpt), "--config", str(config), "--policy", "blind"]
    args += ["--blind-planner", str(tmp_path / "blind.pt"), "--routes", "10010026"]
    one = main([*args, "--workers", "1", "--no-progress", "--out", str(tmp_path / "one")])
    assert torch.get_num_threads() == threads  # the caller's thread count is left as it was
    assert set(one["rows"]) == {"blind", "tiny"}
    two = main([*args, "--workers", "2", "--no-progress", "--out", str(tmp_path / "two")])
    assert one["rows"] == two["rows"]
