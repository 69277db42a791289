"""rl-report's statistics and grouping, on run directories written here with known numbers."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from rl_cli.analysis.aggregate import iqm
from rl_cli.analysis.run_reader import find_runs, write_sweep_index
from rl_cli.commands.report import bootstrap_ci, group_runs, legend_label, report

from .conftest import report_cli

RL_REPORT = Path(sys.executable).parent / "rl-report"


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def make_run(path: Path, algo: str, env: str, seed: int, steps: list[int], returns: list[float],
             total_steps: int | None = None, extra: tuple[str, ...] = ()) -> Path:
    (path / ".hydra").mkdir(parents=True)
    config = {"algo": {"name": algo}, "env": {"id": env}, "seed": seed, "total_steps": total_steps or steps[-1]}
    (path / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    overrides = [f"algo={algo}", f"env={env.lower()}", f"seed={seed}", *extra]
    (path / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    with open(path / "eval.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["step", "episodes", "return_mean"])
        writer.writerows([s, 10, r] for s, r in zip(steps, returns, strict=True))
    return path


def test_iqm_is_rliables_trimmed_mean():
    # n = 8: int(0.25 * 8) = 2 values dropped at each end -> mean of 3, 4, 5, 6
    assert iqm(np.arange(1, 9)) == pytest.approx(4.5)
    # n = 5: one value dropped at each end (the outlier 100 and the 1) -> mean of 2, 3, 4
    assert iqm(np.array([100.0, 1, 3, 2, 4])) == pytest.approx(3.0)
    # n = 3: int(0.75) = 0 dropped, so with three seeds the IQM is the plain mean, as in rliable
    assert iqm(np.array([10.0, 20, 90])) == pytest.approx(40.0)
    from scipy.stats import trim_mean  # here, not at collection: scipy.stats costs every worker ~1.5 s

    values = np.random.default_rng(1).normal(size=11)
    assert iqm(values) == pytest.approx(trim_mean(values, 0.25))
    assert iqm(np.array([5.0])) == 5.0


def test_bootstrap_interval_brackets_the_mean_and_narrows_with_confidence():
    values = np.random.default_rng(0).normal(100, 10, size=12)
    low95, high95 = bootstrap_ci(values, 0.95, 2000)
    low50, high50 = bootstrap_ci(values, 0.50, 2000)
    assert values.min() < low95 < low50 < values.mean() < high50 < high95 < values.max()
    # the percentile interval of the mean is about mean +- 1.96 standard errors
    assert high95 - low95 == pytest.approx(2 * 1.96 * values.std() / np.sqrt(12), rel=0.25)
    assert bootstrap_ci(np.array([3.0]), 0.95, 1000) == (3.0, 3.0)
    assert bootstrap_ci(np.array([3.0, 3.0]), 0.95, 1000) == (3.0, 3.0)


def test_runs_group_by_env_and_variant_and_the_table_is_over_seeds(tmp_path):
    finals = {("td3", 0): 10.0, ("td3", 1): 20.0, ("td3", 2): 60.0, ("ddpg", 0): 5.0, ("ddpg", 1): 7.0}
    for i, ((algo, seed), final) in enumerate(finals.items()):
        make_run(tmp_path / "sweep" / f"{i}_job", algo, "Hopper-v5", seed, [1000, 2000], [0.0, final])
    make_run(tmp_path / "sweep" / "9_job", "td3", "HalfCheetah-v5", 0, [1000, 2000], [1.0, 2.0])
    out = report([tmp_path / "sweep"], None, resamples=500)
    rows = {(r["env"], r["variant"]): r for r in read_csv(out / "report.csv")}
    assert set(rows) == {("Hopper-v5", "td3"), ("Hopper-v5", "ddpg"), ("HalfCheetah-v5", "td3")}
    td3 = rows[("Hopper-v5", "td3")]
    assert int(td3["seeds"]) == 3
    assert float(td3["mean"]) == pytest.approx(30.0)
    assert float(td3["std"]) == pytest.approx(np.std([10, 20, 60], ddof=1))
    assert float(td3["iqm"]) == pytest.approx(iqm(np.array([10.0, 20, 60])))
    assert 10 <= float(td3["ci_low"]) <= 30 <= float(td3["ci_high"]) <= 60
    assert (out / "curves.png").stat().st_size > 10_000
    assert "| Hopper-v5 | ddpg | 2 | 2000 | 6.0 |" in (out / "report.md").read_text()


def test_differing_overrides_make_variants_but_seeds_do_not(tmp_path):
    for i, (noise, seed) in enumerate([("ou", 0), ("ou", 1), ("gaussian", 0), ("gaussian", 1)]):
        make_run(tmp_path / f"{i}_job", "td3", "Hopper-v5", seed, [1000], [float(i)], extra=(f"noise={noise}",))
    groups = group_runs(find_runs([tmp_path]))
    assert [(g.variant, len(g.runs)) for g in groups] == [("td3 noise=gaussian", 2), ("td3 noise=ou", 2)]


def test_algo_hyperparameter_overrides_make_variants(tmp_path):
    for i, (tau, seed) in enumerate([("0.005", 0), ("0.01", 0), ("0.005", 1)]):
        make_run(tmp_path / f"{i}_job", "td3", "Hopper-v5", seed, [1000], [float(i)], extra=(f"algo.tau={tau}",))
    groups = group_runs(find_runs([tmp_path]))
    assert [(g.variant, len(g.runs)) for g in groups] == [("td3 algo.tau=0.005", 2), ("td3 algo.tau=0.01", 1)]


def test_unfinished_and_uneven_runs_are_named_in_warnings(tmp_path):
    make_run(tmp_path / "0_a", "td3", "Hopper-v5", 0, [1000, 2000, 3000], [1.0, 2.0, 3.0])
    make_run(tmp_path / "1_b", "td3", "Hopper-v5", 1, [1000, 2000], [1.0, 5.0], total_steps=3000)
    (tmp_path / "2_c" / ".hydra").mkdir(parents=True)
    make_run(tmp_path / "3_d", "td3", "Hopper-v5", 2, [1000], [1.0])
    (tmp_path / "3_d" / "eval.csv").write_text("step,episodes,return_mean\n")  # started, no eval yet
    result = subprocess.run([str(RL_REPORT), str(tmp_path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert any("unfinished run" in w and "1_b" in w and "2000 of 3000" in w for w in warnings), warnings
    assert any("different steps (2000..3000)" in w for w in warnings), warnings
    assert any("no evaluation yet" in w and "3_d" in w for w in warnings), warnings
    row = read_csv(tmp_path / "report.csv")[0]
    assert (row["seeds"], row["steps_min"], row["steps_max"]) == ("2", "2000", "3000")
    assert float(row["mean"]) == pytest.approx(4.0)  # each run's last eval: 3 and 5
    assert "## Warnings" in (tmp_path / "report.md").read_text()
    index = write_sweep_index(tmp_path)
    statuses = {row["dir"]: row["status"] for row in read_csv(index)}
    assert statuses == {"0_a": "finished", "1_b": "unfinished", "3_d": "no-eval"}


@pytest.mark.parametrize(("args", "needle"), [
    (["/no/such/dir"], "/no/such/dir: no such directory"),
    (["{empty}"], "holds no run directory"),
    (["{empty}", "{empty}"], "pass --out DIR"),
    (["{empty}", "--confidence", "1.5"], "--confidence=1.5"),
    (["{bad}"], "eval.csv: line 2"),
    (["{bad}/eval.csv"], "eval.csv is a file: give run directories"),  # not reported as a bad --out
])
def test_rl_report_bad_input_is_one_line(tmp_path, args, needle):
    (tmp_path / "empty").mkdir()
    bad = make_run(tmp_path / "bad", "td3", "Hopper-v5", 0, [1000], [1.0])
    (bad / "eval.csv").write_text("step,episodes,return_mean\n1000,10,oops\n")
    args = [a.format(empty=tmp_path / "empty", bad=bad) for a in args]
    result = report_cli(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], result.stderr
    assert not (tmp_path / "empty" / "report.md").exists()


def test_legend_label_wraps_long_variants_at_spaces_and_keeps_every_override():
    variant = ("td3 algo.batch_size=100 algo.lr_actor=0.001 algo.lr_critic=0.001 learning_starts=1000 "
               "network.hidden_sizes=[400,300]")
    label = legend_label(variant, 3, width=44)
    lines = label.split("\n")
    assert len(lines) > 1
    assert all(len(line) <= 44 for line in lines)
    assert label.replace("\n", " ") == f"{variant} (n=3)"
    assert legend_label("td3", 2) == "td3 (n=2)"


@pytest.mark.parametrize("name", ["report.md", "report.csv", "curves.png", "aggregate.csv", "aggregate.png"])
def test_out_never_replaces_or_removes_a_file_rl_report_did_not_write(tmp_path, name):
    """--out docs/ that holds the user's own report.md (or any name the report uses): one line, the file kept.
    The single-task report would otherwise also have deleted an aggregate.csv/png there as stale."""
    run = make_run(tmp_path / "runs" / "a", "td3", "Hopper-v5", 0, [1000, 2000], [1.0, 2.0])
    out = tmp_path / "docs"
    out.mkdir()
    (out / name).write_bytes(b"the user's own notes\n")
    result = report_cli(str(run), "--out", str(out))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and f"holds a {name} that rl-report did not write" in lines[0], result.stderr
    assert sorted(p.name for p in out.iterdir()) == [name] and (out / name).read_bytes() == b"the user's own notes\n"


def test_a_report_rewritten_into_its_own_directory_replaces_its_files(tmp_path):
    """One task (with an aggregate), then two without references (none): the second report replaces the first
    one's files and removes its aggregate, which would no longer match the runs."""
    hopper = make_run(tmp_path / "runs" / "a", "td3", "Hopper-v5", 0, [1000, 2000], [1.0, 2.0])
    cheetah = make_run(tmp_path / "runs" / "b", "td3", "HalfCheetah-v5", 0, [1000, 2000], [3.0, 4.0])
    out = tmp_path / "docs"
    assert report_cli(str(hopper), "--out", str(out)).returncode == 0
    assert (out / "aggregate.csv").exists() and (out / "aggregate.png").exists()
    result = report_cli(str(hopper), str(cheetah), "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in out.iterdir()) == ["curves.png", "report.csv", "report.md"]
    assert sorted(row["env"] for row in read_csv(out / "report.csv")) == ["HalfCheetah-v5", "Hopper-v5"]


def test_a_copied_job_directory_counts_its_seed_once_and_says_so(tmp_path, capsys):
    """A copy of a job (same seed, same config) once passed for a second seed: the mean moved and the interval
    narrowed with no word. It counts once, with a warning naming both directories."""
    for i, (seed, final) in enumerate(((0, 10.0), (1, 30.0))):
        make_run(tmp_path / "sweep" / f"{i}_job", "td3", "Hopper-v5", seed, [1000, 2000], [0.0, final])
    subprocess.run(["cp", "-a", str(tmp_path / "sweep" / "1_job"), str(tmp_path / "sweep" / "2_copy")], check=True)
    out = report([tmp_path / "sweep"], None, resamples=200)
    row = read_csv(out / "report.csv")[0]
    assert int(row["seeds"]) == 2 and float(row["mean"]) == pytest.approx(20.0)  # not 3 seeds, mean 23.3
    err = capsys.readouterr().err
    sweep = tmp_path / "sweep"
    assert f"seed 1 again in {sweep / '2_copy'} (as in {sweep / '1_job'}): counted once" in err


def test_an_env_kwargs_override_makes_a_variant_of_its_own(tmp_path):
    """+env.kwargs.* changes the task (Ant's v4 observation): pooled with the plain runs it passed for their seeds."""
    make_run(tmp_path / "sweep" / "0_job", "sac", "Ant-v5", 0, [1000, 2000], [0.0, 10.0])
    make_run(tmp_path / "sweep" / "1_job", "sac", "Ant-v5", 0, [1000, 2000], [0.0, 30.0],
             extra=("+env.kwargs.include_cfrc_ext_in_observation=false",))
    out = report([tmp_path / "sweep"], None, resamples=200)
    variants = {r["variant"]: float(r["mean"]) for r in read_csv(out / "report.csv")}
    assert variants == {"sac": 10.0, "sac env.kwargs.include_cfrc_ext_in_observation=false": 30.0}
