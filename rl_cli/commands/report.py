"""rl-report: aggregate runs over seeds into learning curves (PNG) and a table of final returns (Markdown + CSV).

    rl-report outputs/multirun/<sweep-dir>            # writes curves.png, report.md, report.csv there
    rl-report runA runB runC --out reports/hopper

Runs are grouped by environment and variant: the algorithm plus any override that differs between the runs
(seeds aside). Curves show the mean over seeds and a bootstrap confidence band of the mean; the table gives each
group's final returns (each run's last evaluation) with mean, std, IQM (mean of the middle 50%) and the bootstrap
confidence interval of the mean. IQM is rliable's: scipy.stats.trim_mean(x, 0.25).

Across tasks (rl_cli/analysis/aggregate.py): with ``--normalize`` (per-task references), each variant's IQM over
all its runs and tasks with a stratified bootstrap interval, and the probability of improvement between variants, in
aggregate.csv and aggregate.png.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import textwrap
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rl_cli.analysis import aggregate
from rl_cli.analysis.run_reader import RunRecord, find_runs
from rl_cli.errors import ConfigError, RunDirError, os_error_line
from rl_cli.rundir.atomic import written_whole
from rl_cli.rundir.directory import check_can_write

# Overrides that never tell variants apart: the seed is what we aggregate over, the env has its own panel.
# (``algo`` itself is in the label already; ``algo.tau=...`` and the like do make variants.)
# env.id and env.name name the task (runs group by it); env.kwargs, env.num_envs and the like change it: a variant
NOT_A_VARIANT = {"seed", "env", "env.id", "env.name", "resume", "algo", "threads", "device", "total_steps", "logger"}
NOT_A_VARIANT_PREFIXES = ("hydra", "log.", "checkpoint.", "eval.", "logger.")
AGGREGATE_FIELDS = ("statistic", "x", "y", "tasks", "runs", "estimate", "ci_low", "ci_high", "score")
TABLE_FIELDS = ("env", "variant", "seeds", "steps_min", "steps_max", "mean", "std", "iqm", "ci_low", "ci_high",
                "finals")


@dataclass
class Group:
    env: str
    variant: str
    runs: list[RunRecord]

    @property
    def finals(self) -> np.ndarray:
        return np.array([r.final_return for r in self.runs], dtype=np.float64)


def bootstrap_ci(values: np.ndarray, confidence: float, resamples: int, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean; a single value (or all equal) gives a zero-width interval."""
    from scipy.stats import bootstrap

    x = np.asarray(values, dtype=np.float64)
    if len(x) < 2 or np.ptp(x) == 0:
        return float(x.mean()), float(x.mean())
    result = bootstrap((x,), np.mean, confidence_level=confidence, n_resamples=resamples, method="percentile",
                       random_state=np.random.default_rng(seed))
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def _variant_keys(runs: list[RunRecord]) -> list[str]:
    """Override keys whose values differ between runs and that define a variant."""
    values: dict[str, set[str]] = defaultdict(set)
    for run in runs:
        for override in run.overrides:
            key, _, value = override.lstrip("+~").partition("=")
            values[key].add(value)
    per_run = [{o.lstrip("+~").partition("=")[0] for o in run.overrides} for run in runs]
    keys = [k for k, v in values.items() if len(v) > 1 or any(k not in keys for keys in per_run)]
    return sorted(k for k in keys if k not in NOT_A_VARIANT and not k.startswith(NOT_A_VARIANT_PREFIXES))


def group_runs(runs: list[RunRecord]) -> list[Group]:
    keys = _variant_keys(runs)
    groups: dict[tuple[str, str], list[RunRecord]] = defaultdict(list)
    for run in runs:
        given = dict(o.lstrip("+~").partition("=")[::2] for o in run.overrides)
        label = " ".join([run.algo, *(f"{k}={given[k]}" for k in keys if k in given)])
        groups[(run.env_id, label)].append(run)
    return [Group(env, variant, members) for (env, variant), members in sorted(groups.items())]


def count_each_seed_once(groups: list[Group]) -> tuple[list[Group], list[str]]:
    """A seed counts once in its group: a second run of the same seed and configuration (a copied job directory,
    a rerun elsewhere) would pass for another seed and narrow the interval. The first by path is kept; a note
    names the others."""
    kept_groups, notes = [], []
    for group in groups:
        kept: dict[object, RunRecord] = {}
        for run in sorted(group.runs, key=lambda r: str(r.path)):
            if run.seed is not None and run.seed in kept:
                notes.append(f"{group.env} / {group.variant}: seed {run.seed} again in {run.path} (as in "
                             f"{kept[run.seed].path}): counted once")
                continue
            kept[run.seed if run.seed is not None else id(run)] = run
        kept_groups.append(Group(group.env, group.variant, list(kept.values())))
    return kept_groups, notes


def curve(group: Group, confidence: float, resamples: int) -> tuple[np.ndarray, ...]:
    """(steps, mean, ci_low, ci_high, seeds) at every eval step any run of the group reached."""
    by_step: dict[int, list[float]] = defaultdict(list)
    for run in group.runs:
        for step, value in zip(run.eval_steps, run.eval_returns, strict=True):
            by_step[step].append(value)
    steps = np.array(sorted(by_step))
    means, lows, highs, counts = [], [], [], []
    for step in steps:
        values = np.array(by_step[step])
        low, high = bootstrap_ci(values, confidence, resamples, seed=int(step))
        means.append(values.mean())
        lows.append(low)
        highs.append(high)
        counts.append(len(values))
    return steps, np.array(means), np.array(lows), np.array(highs), np.array(counts)


def table_rows(groups: list[Group], confidence: float, resamples: int) -> list[dict[str, object]]:
    rows = []
    for group in groups:
        finals = group.finals
        low, high = bootstrap_ci(finals, confidence, resamples)
        steps = [r.last_step for r in group.runs]
        rows.append({"env": group.env, "variant": group.variant, "seeds": len(finals), "steps_min": min(steps),
                     "steps_max": max(steps), "mean": float(finals.mean()),
                     "std": float(finals.std(ddof=1)) if len(finals) > 1 else 0.0, "iqm": float(aggregate.iqm(finals)),
                     "ci_low": low, "ci_high": high, "finals": " ".join(f"{v:.1f}" for v in finals)})
    return rows


def check_runs(runs: list[RunRecord], groups: list[Group]) -> list[str]:
    """Warnings for what the aggregate hides: unfinished runs, runs without evals, groups of mixed lengths."""
    notes = []
    for run in runs:
        if run.status == "unfinished":
            notes.append(f"unfinished run (last eval at step {run.last_step} of {run.total_steps}): {run.path}")
    for group in groups:
        ends = sorted({r.last_step for r in group.runs})
        if len(ends) > 1:
            notes.append(f"{group.env} / {group.variant}: runs end at different steps ({ends[0]}..{ends[-1]}); "
                         "final returns are each run's last eval, curves average the runs that reached each step")
    return notes


def legend_label(variant: str, runs: int, width: int = 44) -> str:
    """The variant and its seed count, wrapped at spaces so a long sweep label cannot squeeze the axes."""
    return textwrap.fill(f"{variant} (n={runs})", width=width, break_long_words=False, break_on_hyphens=False)


def plot_curves(groups: list[Group], path: Path, confidence: float, resamples: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = sorted({g.env for g in groups})
    fig, axes = plt.subplots(1, len(envs), figsize=(5.5 * len(envs), 4.2), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=True):
        for group in (g for g in groups if g.env == env):
            steps, mean, low, high, _ = curve(group, confidence, resamples)
            (line,) = ax.plot(steps, mean, label=legend_label(group.variant, len(group.runs)))
            ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set_title(env)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("eval return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    fig.suptitle(f"mean over seeds, {confidence:.0%} bootstrap CI", fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def variant_scores(groups: list[Group], normalize: dict[str, tuple[float, float]] | None) -> dict[str, dict]:
    """variant -> task -> final scores of its runs: normalised by the references, or raw returns when there are
    none (then only a single task can be aggregated: see aggregate_note)."""
    variants: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    for group in groups:
        finals = group.finals
        variants[group.variant][group.env] = finals if normalize is None else \
            aggregate.normalise(finals, normalize[group.env])
    return dict(sorted(variants.items()))


def check_references(groups: list[Group], normalize: dict[str, tuple[float, float]] | None) -> None:
    """Every task of the report needs a reference once --normalize is given: say which one lacks it."""
    if normalize is None:
        return
    missing = sorted({g.env for g in groups} - set(normalize))
    if missing:
        raise ConfigError(f"--normalize has no reference for {', '.join(missing)}: add TASK=low:high for each task "
                          f"(given: {', '.join(sorted(normalize))})")


def aggregate_table(groups: list[Group], normalize: dict[str, tuple[float, float]] | None, confidence: float,
                    resamples: int) -> tuple[list[dict[str, object]], str]:
    """aggregate.csv's rows and the line report.md says about them (why there are none, when there are none)."""
    tasks = sorted({g.env for g in groups})
    if normalize is None and len(tasks) > 1:
        return [], ("Across tasks: pass --normalize TASK=low:high,... (e.g. random and expert scores) for rliable's "
                    "IQM and probability of improvement over all tasks.")
    score = "return" if normalize is None else "normalised score"
    rows = aggregate.aggregate_rows(variant_scores(groups, normalize), confidence, resamples, score)
    where = "" if normalize is None else " normalised per task by " + ", ".join(
        f"{t} [{normalize[t][0]:g}, {normalize[t][1]:g}]" for t in tasks)
    return rows, (f"Aggregate over {len(tasks)} task(s) (rliable, Agarwal et al. 2021): final scores{where}; IQM over "
                  f"all runs and tasks of a variant with a {confidence:.0%} stratified bootstrap interval (runs "
                  "resampled within each task); P(x>y) averaged over the tasks both ran, ties counted 1/2.")


def write_markdown(rows: list[dict[str, object]], notes: list[str], runs: list[RunRecord], path: Path,
                   confidence: float, aggregate_rows: list[dict[str, object]] | None = None,
                   aggregate_line: str = "") -> None:
    lines = ["# rl-report", "", f"{len(runs)} runs. Final return = each run's last evaluation; "
             f"CI = {confidence:.0%} percentile bootstrap of the mean over seeds.", "",
             "| env | variant | seeds | steps | mean | std | IQM | CI | finals |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        steps = f"{r['steps_min']}" if r["steps_min"] == r["steps_max"] else f"{r['steps_min']}..{r['steps_max']}"
        lines.append(f"| {r['env']} | {r['variant']} | {r['seeds']} | {steps} | {r['mean']:.1f} | {r['std']:.1f} | "
                     f"{r['iqm']:.1f} | [{r['ci_low']:.1f}, {r['ci_high']:.1f}] | {r['finals']} |")
    if aggregate_line:
        lines += ["", "## Across tasks", "", aggregate_line]
    if aggregate_rows:
        lines += ["", "| statistic | x | y | tasks | runs | estimate | CI |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['statistic']} | {r['x']} | {r['y']} | {r['tasks']} | {r['runs']} | {r['estimate']:.3f} | "
                  f"[{r['ci_low']:.3f}, {r['ci_high']:.3f}] |" for r in aggregate_rows]
        lines += ["", "![aggregate](aggregate.png)"]
    if notes:
        lines += ["", "## Warnings", "", *(f"- {n}" for n in notes)]
    lines += ["", "![learning curves](curves.png)", "", "## Runs", "",
              *(f"- `{r.path}`: {r.algo} on {r.env_id}, seed {r.seed}, step {r.last_step}, {r.status}" for r in runs)]
    path.write_text("\n".join(lines) + "\n")


REPORT_FILES = ("report.md", "report.csv", "curves.png", "aggregate.csv", "aggregate.png")


def written_by_report(path: Path) -> bool:
    """Whether a file named like one of the report's is one rl-report wrote (its first line or PNG metadata)."""
    try:
        with open(path, "rb") as handle:
            head = handle.read(4096)
    except OSError:
        return False
    if not head:  # empty: nothing of anyone's to keep (an older rl-report cut short by a full disk left such files)
        return True
    first = head.split(b"\n", 1)[0].decode("utf-8", "replace")
    if path.suffix == ".png":
        return head.startswith(b"\x89PNG") and b"Matplotlib" in head
    return first == "# rl-report" or first.startswith((",".join(TABLE_FIELDS[:3]), ",".join(AGGREGATE_FIELDS[:3])))


def check_out_dir(out: Path) -> None:
    """--out must be a directory that exists or can be made, and can be written, and where it holds a file named
    like the report's (report.md, ...), that file must be an earlier report's: someone's own is never replaced."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file, not a directory")
    for name in REPORT_FILES:
        if (out / name).exists() and not written_by_report(out / name):
            raise ConfigError(f"--out {out} holds a {name} that rl-report did not write: it was left as it is; "
                              "give another --out")
    try:
        check_can_write(out, "--out ")
    except RunDirError as exc:
        raise ConfigError(str(exc)) from exc


def report(paths: list[Path], out: Path | None, confidence: float = 0.95, resamples: int = 2000,
           normalize: dict[str, tuple[float, float]] | None = None) -> Path:
    """Write curves.png, report.md and report.csv for the runs under paths; returns the output directory."""
    if out is None:
        if len(paths) != 1:
            raise ConfigError("several paths given: pass --out DIR for the report")
        out = Path(paths[0])
    all_runs = find_runs(paths)  # first: a path that is a file is named as such, not as a bad --out
    check_out_dir(out)
    if not any(r.eval_steps and not r.mixed for r in all_runs):
        raise ConfigError(f"{', '.join(map(str, paths))}: no run has an evaluation row yet")
    return write_report(all_runs, out, confidence, resamples, normalize=normalize)


def write_report(all_runs: list[RunRecord], out: Path, confidence: float = 0.95, resamples: int = 2000, *,
                 normalize: dict[str, tuple[float, float]] | None = None) -> Path:
    """The report of runs already read (rl-report's, or records kept elsewhere such as the MuJoCo benchmark's)."""
    notes = [problem for r in all_runs for problem in r.problems]
    notes += [f"rows of two runs in one eval.csv, left out: {r.path}" for r in all_runs if r.mixed]
    notes += [f"no evaluation yet, left out: {r.path}" for r in all_runs if not r.eval_steps and not r.mixed]
    runs = [r for r in all_runs if r.eval_steps and not r.mixed]
    if not runs:
        raise ConfigError("no run has an evaluation row yet")
    groups, repeated = count_each_seed_once(group_runs(runs))
    notes += repeated
    runs = [run for group in groups for run in group.runs]
    check_references(groups, normalize)
    notes += check_runs(runs, groups)
    rows = table_rows(groups, confidence, resamples)
    across, across_line = aggregate_table(groups, normalize, confidence, resamples)
    out.mkdir(parents=True, exist_ok=True)
    # each file is written whole or not at all: a full disk leaves the earlier report's, never a file cut short
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with written_whole(out / "curves.png") as temp:
            plot_curves(groups, temp, confidence, resamples)
        if across:
            with written_whole(out / "aggregate.png") as temp:
                aggregate.plot_aggregate(across, temp, confidence)
    if not across:  # an earlier report's aggregate would no longer match these runs
        for stale in ("aggregate.csv", "aggregate.png"):
            (out / stale).unlink(missing_ok=True)
    else:
        with written_whole(out / "aggregate.csv") as temp, open(temp, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=AGGREGATE_FIELDS, lineterminator="\n")
            writer.writeheader()
            writer.writerows(across)
    with written_whole(out / "report.csv") as temp, open(temp, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=TABLE_FIELDS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    with written_whole(out / "report.md") as temp:
        write_markdown(rows, notes, runs, temp, confidence, across, across_line)
    for note in notes:
        print(f"warning: {note}", file=sys.stderr)
    return out


def cli(argv: list[str] | None = None) -> None:
    """Console entry for rl-report."""
    parser = argparse.ArgumentParser(prog="rl-report", description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+", type=Path, help="sweep directories or run directories")
    parser.add_argument("--out", type=Path, default=None, help="output directory (default: the one path given)")
    parser.add_argument("--confidence", type=float, default=0.95, help="confidence level of the bootstrap CI")
    parser.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples")
    parser.add_argument("--normalize", default=None, metavar="REFS",
                        help="per-task references for the aggregate across tasks: TASK=low:high[,TASK=score] "
                             "(e.g. random:expert scores, or a published score) or a YAML file TASK: [low, high]")
    args = parser.parse_args(argv)
    if not 0 < args.confidence < 1:
        parser.exit(2, f"error: --confidence={args.confidence} is not allowed: must be in (0, 1)\n")
    if args.resamples < 100:
        parser.exit(2, f"error: --resamples={args.resamples} is not allowed: must be >= 100\n")
    try:
        normalize = None if args.normalize is None else aggregate.parse_normalize(args.normalize)
        out = report(args.paths, args.out, args.confidence, args.resamples, normalize)
    except ConfigError as exc:
        parser.exit(2, f"error: {exc}\n")
    except KeyboardInterrupt:
        parser.exit(130, "stopped by Ctrl-C\n")
    except Exception as exc:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        if isinstance(exc, OSError):
            parser.exit(1, f"error: {os_error_line(exc)}\n")
        first = (str(exc).strip().splitlines() or [""])[0]
        parser.exit(1, f"error: unexpected {type(exc).__name__}: {first} (HYDRA_FULL_ERROR=1 shows the traceback)\n")
    extra = f", {out / 'aggregate.csv'}, {out / 'aggregate.png'}" if (out / "aggregate.csv").is_file() else ""
    print(f"report: {out / 'report.md'}, {out / 'report.csv'}, {out / 'curves.png'}{extra}")


if __name__ == "__main__":
    cli()
