"""The step-time benchmark runs and prints every figure it promises (it is not a timed test)."""

from __future__ import annotations

import re

import pytest

from benchmarks import step_time


def test_prints_clean_and_ma2t_with_the_floor(capsys: pytest.CaptureFixture[str]):
    step_time.main(
        ["--methods", "ma2t", "--repeats", "1", "--warmup", "0", "--model-arg", "dim=16",
         "--model-arg", "num_queries=8", "--model-arg", "history=1"]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert "{'dim': 16, 'num_queries': 8, 'history': 1}" in out
    assert re.search(r"clean\s+\d+\.\d+ s\s+x 1\.00", out)
    line = re.search(r"ma2t \(K=5, 5 pts\)\s+(\d+\.\d+) s\s+x\s*(\d+\.\d+).*floor x(\d+\.\d+)", out)
    assert line, out
    assert float(line.group(3)) > 1.0
    # the schedules, paired with the same clean steps; free also per batch (its m replays)
    for row in ("ma2t fgsm_rs \\(K=1\\)", "ma2t free \\(1 replay\\)", "ma2t free x4",
                "ma2t warm_start \\(K=1\\)"):  # fmt: skip
        assert re.search(rf"{row}.*\d+\.\d+ s\s+x\s*\d+\.\d+ \[x", out), (row, out)
    assert "epoch-level" in out


def test_a_malformed_model_argument_is_named():
    with pytest.raises(SystemExit):
        step_time.main(["--model-arg", "occ_stride"])


def test_attention_layout_benchmark_compares_equal_models(capsys: pytest.CaptureFixture[str]):
    from benchmarks import attention_layout

    attention_layout.main(["--rounds", "1"])
    out = capsys.readouterr().out
    difference = re.search(r"largest loss difference (\S+)", out)
    assert difference and float(difference.group(1)) < 1e-4, out
    for name in ("nn.MultiheadAttention", "MultiHeadAttention"):
        assert re.search(rf"{re.escape(name)}: clean step \d+\.\d+ s, inner iteration", out), out


def test_the_ratio_pairs_each_round_with_its_clean_step():
    # a slow spell in round 2 doubles both steps: the paired ratio stays 4, the median of each
    # method over the rounds would give 8 / 2 = 4 here only by luck of the order
    ratio, q1, q3 = step_time.paired_ratio([4.0, 8.0, 4.4], [1.0, 2.0, 1.0])
    assert ratio == pytest.approx(4.0)
    assert (q1, q3) == pytest.approx((4.0, 4.2))
    assert step_time.paired_ratio([3.0], [1.0]) == (3.0, 3.0, 3.0)
