"""rliable's aggregate across tasks, on inputs whose answers are worked out by hand, and through rl-report."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from rl_cli.analysis.aggregate import (
    improvement_ci,
    parse_normalize,
    pooled_iqm,
    probability_of_improvement,
    stratified_iqm_ci,
    task_improvement,
)

from .conftest import report_cli
from .test_report import make_run


def test_probability_of_improvement_by_hand():
    # task a: x = 1, 2, 3 against y = 2, 2, 0. x=1 beats 0 (1); x=2 ties 2, 2 (1/2 + 1/2) and beats 0 (1);
    # x=3 beats all three (3): 6 of 9 pairs -> 2/3. Task b: 5 against 1 and 9 -> 1/2. Mean over tasks: 7/12.
    x = {"a": np.array([1.0, 2, 3]), "b": np.array([5.0])}
    y = {"a": np.array([2.0, 2, 0]), "b": np.array([1.0, 9])}
    assert task_improvement(x["a"], y["a"]) == pytest.approx(2 / 3)
    assert probability_of_improvement(x, y) == pytest.approx(7 / 12)
    assert probability_of_improvement(y, x) == pytest.approx(1 - 7 / 12)  # P(X>Y) + P(Y>X) = 1 with ties halved
    # the Mann-Whitney U statistic over N K, as rliable computes it, on random runs with ties
    rng = np.random.default_rng(0)
    u, v = rng.integers(0, 5, size=7).astype(float), rng.integers(0, 5, size=4).astype(float)
    from scipy.stats import mannwhitneyu  # here, not at collection (a second of each xdist worker's start)

    assert task_improvement(u, v) == pytest.approx(mannwhitneyu(u, v).statistic / (7 * 4))
    # a task only one variant ran is left out
    assert probability_of_improvement({**x, "c": np.array([100.0])}, y) == pytest.approx(7 / 12)


def test_pooled_iqm_by_hand():
    # 8 scores over two tasks pooled: int(0.25 * 8) = 2 dropped at each end: mean of 0.3, 0.4, 0.5, 0.6 = 0.45
    scores = {"a": np.array([0.1, 0.5, 0.9, 0.3]), "b": np.array([0.6, 0.2, 0.4, 1.0])}
    assert pooled_iqm(scores) == pytest.approx(0.45)


def test_the_bootstrap_is_stratified_by_task():
    # each task's runs agree, so a resample within tasks always holds two 0s and two 1s: IQM 0.5 every time.
    # Resampling the pooled runs instead would draw e.g. four 0s and give a wide interval.
    scores = {"a": np.array([0.0, 0.0]), "b": np.array([1.0, 1.0])}
    assert stratified_iqm_ci(scores, resamples=500) == (0.5, 0.5)
    assert improvement_ci({"a": np.array([1.0, 1.0])}, {"a": np.array([0.0, 0.0])}, resamples=500) == (1.0, 1.0)
    # with spread the interval holds the estimate, and a larger confidence gives a wider one
    rng = np.random.default_rng(3)
    spread = {"a": rng.normal(size=10), "b": rng.normal(2.0, size=10)}
    low, high = stratified_iqm_ci(spread, 0.9, 2000)
    wide_low, wide_high = stratified_iqm_ci(spread, 0.99, 2000)
    assert wide_low <= low < pooled_iqm(spread) < high <= wide_high


@pytest.mark.parametrize(("spec", "expected"), [
    ("Hopper-v5=-20:3234,HalfCheetah-v5=-280:12135", {"Hopper-v5": (-20.0, 3234.0),
                                                      "HalfCheetah-v5": (-280.0, 12135.0)}),
    ("Hopper-v5=2410", {"Hopper-v5": (0.0, 2410.0)}),  # a published figure: score / figure
])
def test_normalize_references_inline(spec, expected):
    assert parse_normalize(spec) == expected


def test_normalize_references_from_yaml(tmp_path):
    path = tmp_path / "refs.yaml"
    path.write_text("Hopper-v5: [-20, 3234]\nHalfCheetah-v5: {low: -280, high: 12135}\nWalker2d-v5: 4000\n")
    assert parse_normalize(str(path)) == {"Hopper-v5": (-20.0, 3234.0), "HalfCheetah-v5": (-280.0, 12135.0),
                                          "Walker2d-v5": (0.0, 4000.0)}


def _two_tasks(root):
    # td3 beats ddpg on every pair of Hopper runs; on HalfCheetah they tie at one pair of values
    finals = {("td3", "Hopper-v5"): [30, 50], ("ddpg", "Hopper-v5"): [10, 20],
              ("td3", "HalfCheetah-v5"): [200, 400], ("ddpg", "HalfCheetah-v5"): [200, 0]}
    i = 0
    for (algo, env), values in finals.items():
        for seed, value in enumerate(values):
            make_run(root / f"{i}_job", algo, env, seed, [1000], [float(value)])
            i += 1


def test_rl_report_aggregates_across_tasks(tmp_path):
    _two_tasks(tmp_path / "sweep")
    result = report_cli(str(tmp_path / "sweep"), "--normalize", "Hopper-v5=0:100,HalfCheetah-v5=0:400",
                        "--resamples", "500")
    assert result.returncode == 0, result.stderr
    with open(tmp_path / "sweep" / "aggregate.csv", newline="") as handle:
        rows = {(r["statistic"], r["x"], r["y"]): r for r in csv.DictReader(handle)}
    # normalised: td3 0.3, 0.5 | 0.5, 1.0; ddpg 0.1, 0.2 | 0.5, 0.0. Four scores each: one dropped at each end
    td3, ddpg = rows[("iqm", "td3", "")], rows[("iqm", "ddpg", "")]
    assert float(td3["estimate"]) == pytest.approx(0.5) and float(ddpg["estimate"]) == pytest.approx(0.15)
    assert (td3["tasks"], td3["runs"], td3["score"]) == ("2", "4", "normalised score")
    assert float(td3["ci_low"]) <= 0.5 <= float(td3["ci_high"])
    # P(ddpg > td3): Hopper 0; HalfCheetah: 200 vs 200 ties (1/2), 200 vs 400 loses, 0 loses twice -> 1/8
    poi = rows[("P(x>y)", "ddpg", "td3")]
    assert float(poi["estimate"]) == pytest.approx((0 + 1 / 8) / 2)
    assert (tmp_path / "sweep" / "aggregate.png").stat().st_size > 5_000
    text = (tmp_path / "sweep" / "report.md").read_text()
    assert "## Across tasks" in text and "| P(x>y) | ddpg | td3 | 2 | 8 | 0.062 |" in text


def test_without_references_tasks_are_not_pooled(tmp_path):
    _two_tasks(tmp_path / "sweep")
    result = report_cli(str(tmp_path / "sweep"), "--resamples", "200")
    assert result.returncode == 0, result.stderr
    assert not (tmp_path / "sweep" / "aggregate.csv").exists()
    assert "pass --normalize" in (tmp_path / "sweep" / "report.md").read_text()


@pytest.mark.parametrize(("spec", "needle"), [
    ("Hopper-v5=0:100", "--normalize has no reference for HalfCheetah-v5"),
    ("Hopper-v5=5:1,HalfCheetah-v5=0:1", "--normalize Hopper-v5=5:1 is not allowed: must be finite with high > low"),
    ("Hopper-v5", "write TASK=low:high"),
    ("{dir}/missing.yaml", "missing.yaml: no such file"),
])
def test_bad_references_are_one_line_and_write_nothing(tmp_path, spec, needle):
    _two_tasks(tmp_path / "sweep")
    result = report_cli(str(tmp_path / "sweep"), "--normalize", spec.format(dir=tmp_path))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], lines
    assert not (tmp_path / "sweep" / "report.md").exists()
