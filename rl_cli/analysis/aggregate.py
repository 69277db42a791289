"""rliable's aggregate across tasks (Agarwal et al. 2021), computed with numpy and scipy (rliable itself fails to
import with today's numpy/arch).

Scores are normalised per task, ``(return - low) / (high - low)``, by references the user names (a random and an
expert score, or 0 and a published figure). Then, for each variant:

- IQM: the interquartile mean of the normalised final scores of all its runs on all tasks pooled
  (``scipy.stats.trim_mean(scores, 0.25)``, as rliable's ``aggregate_iqm``);
- its stratified bootstrap interval: runs are resampled with replacement within each task (each task keeps its
  number of runs), the IQM recomputed, and the percentile interval taken (rliable's default method);
- the probability of improvement of X over Y: for each task, P(X > Y) = (1 / (N K)) sum_i sum_j S(x_i, y_j) with
  S = 1 when x_i > y_j, 1/2 on a tie, 0 otherwise (the Mann-Whitney U statistic over N K), averaged over the tasks
  both ran; with its stratified bootstrap interval (X's and Y's runs resampled within each task).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from rl_cli.errors import ConfigError

Scores = Mapping[str, np.ndarray]  # task -> final scores of one variant's runs on it


def parse_normalize(spec: str) -> dict[str, tuple[float, float]]:
    """``--normalize``: a YAML file (``TASK: [low, high]``, ``TASK: {low: .., high: ..}`` or ``TASK: high``) or
    inline ``TASK=low:high[,TASK=high]``; a single number is a published figure (low 0)."""
    path = Path(spec)
    if path.suffix in (".yaml", ".yml") or path.is_file():
        if not path.is_file():
            raise ConfigError(f"--normalize {spec}: no such file")
        import yaml

        try:
            raw = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise ConfigError(f"--normalize {spec}: not valid YAML ({str(exc).splitlines()[0]})") from exc
        if not isinstance(raw, dict) or not raw:
            raise ConfigError(f"--normalize {spec}: must map each task id to [low, high] (or to a published score)")
        return {str(task): _reference(f"--normalize {spec}: {task}", value) for task, value in raw.items()}
    refs = {}
    for item in filter(None, (part.strip() for part in spec.split(","))):
        task, sep, value = item.partition("=")
        if not sep or not task:
            raise ConfigError(f"--normalize {item!r}: write TASK=low:high (e.g. Hopper-v5=-20:3234), TASK=score, "
                              "or give a YAML file")
        parts = value.split(":")
        refs[task.strip()] = _reference(f"--normalize {task.strip()}", parts if len(parts) > 1 else parts[0])
    if not refs:
        raise ConfigError("--normalize: no task given (TASK=low:high,...)")
    return refs


def _reference(where: str, value: object) -> tuple[float, float]:
    if isinstance(value, Mapping):
        value = [value.get("low", value.get("min", 0.0)), value.get("high", value.get("max"))]
    items = list(value) if isinstance(value, list | tuple) else [0.0, value]
    try:
        low, high = (float(v) for v in items)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}={value!r} is not allowed: must be low:high (two numbers) or one score") \
            from None
    if not (math.isfinite(low) and math.isfinite(high) and high > low):
        raise ConfigError(f"{where}={low:g}:{high:g} is not allowed: must be finite with high > low")
    return low, high


def normalise(returns: np.ndarray, reference: tuple[float, float]) -> np.ndarray:
    low, high = reference
    return (np.asarray(returns, dtype=np.float64) - low) / (high - low)


def iqm(scores: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """rliable's IQM: scipy.stats.trim_mean(x, 0.25), which drops int(0.25 * n) values at each end (none for n < 4,
    so with 3 seeds it is the plain mean)."""
    from scipy.stats import trim_mean

    return trim_mean(np.asarray(scores, dtype=np.float64), 0.25, axis=axis)


def pooled_iqm(scores: Scores) -> float:
    """IQM over all runs and tasks of one variant."""
    return float(iqm(np.concatenate([np.asarray(v, dtype=np.float64) for v in scores.values()])))


def _resample(values: np.ndarray, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(resamples, n): runs drawn with replacement from one task's runs."""
    values = np.asarray(values, dtype=np.float64)
    return values[rng.integers(0, len(values), size=(resamples, len(values)))]


def _interval(estimates: np.ndarray, confidence: float) -> tuple[float, float]:
    tail = (1 - confidence) / 2 * 100
    low, high = np.percentile(estimates, [tail, 100 - tail])
    return float(low), float(high)


def stratified_iqm_ci(scores: Scores, confidence: float = 0.95, resamples: int = 2000,
                      seed: int = 0) -> tuple[float, float]:
    """Percentile interval of the pooled IQM under a bootstrap that resamples runs within each task."""
    rng = np.random.default_rng(seed)
    draws = np.concatenate([_resample(scores[task], resamples, rng) for task in sorted(scores)], axis=1)
    return _interval(np.asarray(iqm(draws, axis=1)), confidence)


def task_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray | float:
    """P(X > Y) on one task, ties counted 1/2; x and y may carry a leading resample axis."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    diff = x[..., :, None] - y[..., None, :]
    return ((diff > 0) + 0.5 * (diff == 0)).mean(axis=(-2, -1))


def probability_of_improvement(x: Scores, y: Scores) -> float:
    """P(X > Y) averaged over the tasks both variants ran."""
    tasks = common_tasks(x, y)
    return float(np.mean([task_improvement(x[t], y[t]) for t in tasks]))


def improvement_ci(x: Scores, y: Scores, confidence: float = 0.95, resamples: int = 2000,
                   seed: int = 0) -> tuple[float, float]:
    """Percentile interval of P(X > Y) under a bootstrap of each variant's runs within each task."""
    rng = np.random.default_rng(seed)
    per_task = [task_improvement(_resample(x[t], resamples, rng), _resample(y[t], resamples, rng))
                for t in common_tasks(x, y)]
    return _interval(np.mean(per_task, axis=0), confidence)


def common_tasks(x: Scores, y: Scores) -> list[str]:
    return sorted(set(x) & set(y))


def aggregate_rows(variants: Mapping[str, Scores], confidence: float, resamples: int,
                   score: str) -> list[dict[str, object]]:
    """aggregate.csv: one IQM row per variant, then one probability-of-improvement row per pair sharing a task."""
    rows: list[dict[str, object]] = []
    for name, scores in variants.items():
        low, high = stratified_iqm_ci(scores, confidence, resamples)
        rows.append({"statistic": "iqm", "x": name, "y": "", "tasks": len(scores),
                     "runs": sum(len(v) for v in scores.values()), "estimate": pooled_iqm(scores),
                     "ci_low": low, "ci_high": high, "score": score})
    names = list(variants)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            tasks = common_tasks(variants[a], variants[b])
            if not tasks:
                continue
            low, high = improvement_ci(variants[a], variants[b], confidence, resamples)
            runs = sum(len(variants[a][t]) + len(variants[b][t]) for t in tasks)
            rows.append({"statistic": "P(x>y)", "x": a, "y": b, "tasks": len(tasks), "runs": runs,
                         "estimate": probability_of_improvement(variants[a], variants[b]), "ci_low": low,
                         "ci_high": high, "score": score})
    return rows


def plot_aggregate(rows: Sequence[Mapping[str, object]], path: Path, confidence: float) -> None:
    """rliable's two pictures: each variant's IQM with its interval, and P(X > Y) for each pair with its interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    iqms = [r for r in rows if r["statistic"] == "iqm"]
    pois = [r for r in rows if r["statistic"] != "iqm"]
    panels = 2 if pois else 1
    height = 1.2 + 0.45 * max(len(iqms), len(pois))
    fig, axes = plt.subplots(1, panels, figsize=(6.0 * panels, height), squeeze=False)
    ax = axes[0][0]
    for i, r in enumerate(iqms):
        ax.plot([r["ci_low"], r["ci_high"]], [i, i], linewidth=6, alpha=0.4, solid_capstyle="butt")
        ax.plot([r["estimate"]], [i], "k|", markersize=14)
    ax.set_yticks(range(len(iqms)), [str(r["x"]) for r in iqms], fontsize="small")
    ax.set_xlabel(f"IQM of {iqms[0]['score'] if iqms else 'score'}")
    ax.invert_yaxis()
    ax.grid(axis="x", alpha=0.3)
    if pois:
        ax = axes[0][1]
        for i, r in enumerate(pois):
            ax.plot([r["ci_low"], r["ci_high"]], [i, i], linewidth=6, alpha=0.4, solid_capstyle="butt")
            ax.plot([r["estimate"]], [i], "k|", markersize=14)
        ax.axvline(0.5, color="grey", linestyle="--", linewidth=1)
        ax.set_xlim(0, 1)
        ax.set_yticks(range(len(pois)), [f"P({r['x']} > {r['y']})" for r in pois], fontsize="small")
        ax.set_xlabel("probability of improvement")
        ax.invert_yaxis()
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle(f"{confidence:.0%} stratified bootstrap intervals", fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)
