"""``ma2t experiment``: every experiment end to end on the tiny preset, resumability, tables."""

from __future__ import annotations

import json
import statistics
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from ma2t_pl.cli import main
from ma2t_pl.experiments import EXPERIMENTS, PRESETS, Workspace, get_experiment, get_preset
from ma2t_pl.experiments.experiment import BASELINES, TableSpec
from ma2t_pl.experiments.tables import (
    ResultsCache,
    paired_differences,
    render,
    render_differences,
    table_values,
)

PLAN = "plan_l2_at_avg"


# CI runs these experiments end to end; the others (main-table, ablations, transfer: about three
# minutes more on 2 cores) run under ``pytest -m slow``.
CI_EXPERIMENTS = ("quickstart", "dwaa", "corruptions")


def _run_tiny(out: Path, names: tuple[str, ...]) -> None:
    """Experiments on the tiny preset; one thread, because tiny tensors gain nothing from two
    and a second thread fighting another process for a core slows every op down many times."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for name in names:
            main(["experiment", name, "--preset", "tiny", "--out", str(out), "--no-progress"])
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny_out(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    out = tmp_path_factory.mktemp("experiments") / "tiny"
    _run_tiny(out, CI_EXPERIMENTS)
    yield out


@pytest.fixture(scope="module")
def tiny_all_out(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    out = tmp_path_factory.mktemp("experiments-all") / "tiny"
    _run_tiny(out, ("all",))
    yield out


def tables_of(out: Path, name: str) -> list[dict]:
    return json.loads((out / name / "tables.json").read_text())["tables"]


@pytest.mark.parametrize(
    "name",
    [n if n in CI_EXPERIMENTS else pytest.param(n, marks=pytest.mark.slow) for n in EXPERIMENTS],
)
def test_every_experiment_writes_complete_planning_tables(
    request: pytest.FixtureRequest, name: str
):
    tiny_out = request.getfixturevalue("tiny_out" if name in CI_EXPERIMENTS else "tiny_all_out")
    assert (tiny_out / name / "tables.md").is_file()
    specs = get_experiment(name, get_preset("tiny")).tables
    tables = tables_of(tiny_out, name)
    assert [t["title"] for t in tables] == [s.title for s in specs]
    for spec, table in zip(specs, tables, strict=True):
        assert list(table["values"]) == spec.rows
        for row in spec.rows:
            assert set(table["values"][row]) == set(spec.columns) | set(spec.averages)
            if spec.metric == PLAN:  # every planning cell is a real number, never a gap
                for col, cell in table["values"][row].items():
                    assert isinstance(cell["mean"], float), (spec.title, row, col)
    markdown = (tiny_out / name / "tables.md").read_text()
    assert all(f"### {s.title}" in markdown for s in specs)


@pytest.mark.slow
def test_main_table_has_the_papers_layout(tiny_all_out: Path):
    table = tables_of(tiny_all_out, "main-table")[0]
    assert table["title"].startswith("Table I (uniad_mini)")
    rows = list(table["values"])
    assert rows == ["fgsm", "mifgsm", "pgd_l1", "pgd_l2", "pgd_linf", "autoattack", "clean"]
    for row in rows:
        cells = table["values"][row]
        members = [cells[m]["mean"] for m in ("F-AT", "P1", "P2", "Pinf")]
        assert cells["AT AVG"]["mean"] == pytest.approx(statistics.fmean(members))
    transfer = tables_of(tiny_all_out, "main-table")[2]
    assert list(transfer["values"]) == ["Vanilla", "Trad. AT (Pinf)", "vad_mini vanilla"]
    for _, method in BASELINES:  # each cell names the transferred attack that did most damage
        assert transfer["values"]["Vanilla"][method]["strongest"], method
    assert (tiny_all_out / "main-table" / "report" / "plan_l2_violin.png").is_file()
    assert (tiny_all_out / "eval" / "figure_uniad_mini_s0" / "sample.png").is_file()


def test_attacks_do_damage_in_the_tables(tiny_out: Path):
    """Sanity of the pipeline, not of the defence: PGD raises the loss it maximises.

    Its objective is the total loss; one step on a tiny two-sample model need not raise the
    planning L2 too (it moved it by -0.01 m on one machine and up on another)."""
    results = json.loads(
        (tiny_out / "eval" / "quickstart_uniad_mini_s0" / "results.json").read_text()
    )
    attacked = results["models"]["Vanilla"]["attacks"]["pgd_linf"]
    assert attacked["damage"] > attacked["clean_damage"]
    values = tables_of(tiny_out, "quickstart")[0]["values"]
    assert values["Vanilla"]["pgd_linf"]["mean"] != values["Vanilla"]["clean"]["mean"]


def test_a_rerun_skips_every_finished_job(tiny_out: Path, capsys: pytest.CaptureFixture):
    stamps = {p: p.stat().st_mtime_ns for p in tiny_out.rglob("done.json")}
    capsys.readouterr()
    main(["experiment", "quickstart", "--preset", "tiny", "--out", str(tiny_out), "--no-progress"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("[")]
    assert lines and all(ln.endswith("done, skipped") for ln in lines)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


def test_an_interrupted_training_resumes_from_its_last_checkpoint(tiny_out: Path):
    done = tiny_out / "runs" / "ma2t_uniad_mini_s0" / "done.json"
    before = json.loads(done.read_text())
    done.unlink()  # as if the process died after its last checkpoint
    main(["experiment", "quickstart", "--preset", "tiny", "--out", str(tiny_out), "--no-progress"])
    assert not done.exists()  # quickstart does not need that run
    main(["experiment", "dwaa", "--preset", "tiny", "--out", str(tiny_out), "--no-progress"])
    after = json.loads(done.read_text())
    assert after["resumed"] is True
    assert after["global_step"] == before["global_step"]


def test_every_training_config_is_written_for_rerunning(tiny_out: Path):
    configs = sorted((tiny_out / "configs").glob("*.yaml"))
    runs = sorted(p.parent.name for p in (tiny_out / "runs").glob("*/done.json"))
    assert [c.stem for c in configs] == runs


def test_unknown_names_are_refused_with_the_known_ones(capsys: pytest.CaptureFixture):
    with pytest.raises(SystemExit):
        main(["experiment", "main-tabel", "--preset", "tiny"])
    assert "main-table" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["experiment", "main-table", "--preset", "huge"])
    assert "tiny, small, paper" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["experiment", "main-table", "--models", "uniad"])
    assert "--models must name models of uniad_mini, vad_mini" in capsys.readouterr().err


def test_models_option_tabulates_other_models_in_the_same_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture
):
    main(
        ["experiment", "main-table", "--preset", "small", "--models", "vad_mini", "--dry-run",
         "--out", str(tmp_path)]
    )  # fmt: skip
    steps = capsys.readouterr().out
    assert "ma2t_vad_mini_s0" in steps and "ma2t_uniad_mini_s0" not in steps
    # the cross-architecture transfer source is the other model's vanilla run
    assert "vanilla_uniad_mini_s0" in steps


@pytest.mark.parametrize("preset", list(PRESETS))
def test_every_experiment_of_every_preset_builds(preset: str):
    # the smoke test runs only tiny; a preset's settings (attack lists, corruption severities,
    # budgets) must at least parse for the others, or their runs fail after hours of training
    for name in EXPERIMENTS:
        experiment = get_experiment(name, get_preset(preset))
        assert experiment.jobs and experiment.tables


def test_cells_are_mean_and_spread_over_seeds(tmp_path: Path):
    ws = Workspace(tmp_path, get_preset("tiny"))
    for seed, value in ((0, 1.0), (1, 2.0), (2, 4.0)):
        results = {"models": {"MA2T": {"attacks": {"pgd_linf": {"metrics": {PLAN: value}}}}}}
        path = ws.evals / f"job_s{seed}" / "results.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(results))
    spec = TableSpec(
        "t", ["pgd_linf"], ["MA2T"],
        {("pgd_linf", "MA2T"): [(f"job_s{s}", "MA2T", "pgd_linf") for s in range(3)]},
    )  # fmt: skip
    cell = table_values(ResultsCache(ws), spec)["pgd_linf"]["MA2T"]
    assert cell["mean"] == pytest.approx(7 / 3)
    assert cell["std"] == pytest.approx(
        ((1 - 7 / 3) ** 2 + (2 - 7 / 3) ** 2 + (4 - 7 / 3) ** 2) ** 0.5 / 2**0.5
    )
    assert "| pgd_linf | 2.33 ± 1.53 |" in render(spec, {"pgd_linf": {"MA2T": cell}})


def test_corruption_summary_averages_the_severities(tiny_out: Path):
    summary, full = tables_of(tiny_out, "corruptions")
    assert summary["title"].startswith("Natural corruptions, mean over severities")
    for row, cells in summary["values"].items():
        members = [v for k, v in full["values"][row].items() if k.startswith("frost:")]
        assert cells["frost (mean)"]["mean"] == pytest.approx(
            statistics.fmean(c["mean"] for c in members)
        )
    markdown = (tiny_out / "corruptions" / "tables.md").read_text()
    assert "| | clean | contrast (mean) | frost (mean) |" in markdown


def test_report_only_tabulates_what_is_done_and_runs_nothing(tmp_path: Path):
    out = tmp_path / "empty"
    main(["experiment", "main-table", "--preset", "tiny", "--out", str(out), "--report-only"])
    assert not (out / "runs").exists()
    table = tables_of(out, "main-table")[0]
    assert all(cell["mean"] is None for row in table["values"].values() for cell in row.values())
    assert "| fgsm | - | - |" in (out / "main-table" / "tables.md").read_text()


def test_paired_differences_pair_each_sample_with_the_reference(tmp_path: Path):
    ws = Workspace(tmp_path, get_preset("tiny"))
    per_sample = {"MA2T": [1.0, 2.0, 3.0, 6.0], "Pinf": [1.5, 2.0, 4.0, 6.5], "Odd": [1.0, 2.0]}
    for label, values in per_sample.items():
        entry = {"metrics": {PLAN: statistics.fmean(values)}, "plan_l2_per_sample": values}
        path = ws.evals / f"white_{label}" / "results.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps({"models": {label: {"attacks": {"pgd_linf": entry}}}}))
    spec = TableSpec(
        "t", ["pgd_linf"], list(per_sample),
        {("pgd_linf", k): [(f"white_{k}", k, "pgd_linf")] for k in per_sample},
        reference_column="MA2T",
    )  # fmt: skip
    diffs = paired_differences(ResultsCache(ws), spec)["pgd_linf"]
    assert diffs["MA2T"] is None  # the reference itself
    # Pinf - MA2T per sample: 0.5, 0, 1, 0.5 -> mean 0.5, stdev sqrt(1/6), se stdev / 2
    assert diffs["Pinf"]["mean"] == pytest.approx(0.5)
    assert diffs["Pinf"]["se"] == pytest.approx((1 / 6) ** 0.5 / 2)
    assert diffs["Pinf"]["n"] == 4
    assert diffs["Odd"] == {"mean": None, "se": None, "n": 0}  # other samples: never paired
    text = render_differences(spec, {"pgd_linf": diffs})
    assert "| pgd_linf | ref | +0.50 ± 0.20* | - |" in text
