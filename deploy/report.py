"""``udwer report``: the paper's figures 3-5 and Table 1 from run directories' logs alone.

A run directory holds ``summary.json`` (method, seed, evaluations), ``episodes.jsonl`` (every training
episode in arrival order) and ``evals.jsonl``. Runs are grouped by method; seeds give the confidence
intervals.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import statistics
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from deploy.comparison import write_statistics  # noqa: E402
from deploy.headline import headline_figures  # noqa: E402
from deploy.play import play  # noqa: E402
from learner.durable import CheckpointError  # noqa: E402
from protocol.envs import OUTCOMES  # noqa: E402
from protocol.methods import METHODS  # noqa: E402
from protocol.records import read_json_lines  # noqa: E402

TABLE1_EPISODES = 4000
WINDOW_EPISODES = 250
"""Training episodes per window of the table of successes over a run (where a long run declines)."""
SMOOTH = 20
RATE_WINDOW = 50
LEGACY_OUTCOMES = {"win": "success", "lose": "failure", "overtime": "timeout"}
TABLE1 = ("success", "timeout", "failure")
STILLS = 6
"""Frames in the strip of each method's solved agent."""

log = logging.getLogger(__name__)


@dataclasses.dataclass
class Run:
    path: Path
    algo: str
    seed: int
    summary: dict
    episodes: list[dict]

    @property
    def solve_threshold(self) -> float | None:
        return self.summary.get("solve_threshold")


def find_runs(paths: list[Path]) -> list[Run]:
    """Every run directory at or below the given paths (a study directory or single runs)."""
    runs = []
    for root in paths:
        for summary_path in sorted({*root.glob("summary.json"), *root.glob("**/summary.json")}):
            summary = json.loads(summary_path.read_text())
            episodes_path = summary_path.parent / "episodes.jsonl"
            episodes = read_json_lines(episodes_path)[0]
            for episode in episodes:
                episode["outcome"] = LEGACY_OUTCOMES.get(episode["outcome"], episode["outcome"])
            runs.append(Run(summary_path.parent, summary["config"]["run"]["algo"], summary["config"]["run"]["seed"],
                            summary, episodes))
    if not runs:
        raise FileNotFoundError(f"no summary.json under {', '.join(map(str, paths))}")
    return runs


def by_algo(runs: list[Run]) -> dict[str, list[Run]]:
    order = list(METHODS)
    groups: dict[str, list[Run]] = {}
    for run in sorted(runs, key=lambda r: (order.index(r.algo) if r.algo in order else len(order), r.algo, r.seed)):
        groups.setdefault(run.algo, []).append(run)
    return groups


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` values (shorter at the start)."""
    csum = np.cumsum(np.insert(values.astype(np.float64), 0, 0.0))
    idx = np.arange(1, len(values) + 1)
    lo = np.maximum(idx - window, 0)
    return (csum[idx] - csum[lo]) / (idx - lo)


def mean_ci(curves: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and 95 % normal-approximation interval across seeds, over the episodes all seeds reached."""
    n = min(len(c) for c in curves)
    stack = np.stack([c[:n] for c in curves])
    mean = stack.mean(axis=0)
    half = 1.96 * stack.std(axis=0, ddof=1) / math.sqrt(len(curves)) if len(curves) > 1 else np.zeros(n)
    return mean, mean - half, mean + half


def plot_band(ax: Axes, curves: list[np.ndarray], label: str, scale: float = 1.0, alpha: float = 0.2,
              rate: bool = False) -> None:
    """Mean across seeds as a line, its 95 % interval as a band (kept inside [0, 1] for a ``rate``)."""
    mean, lo, hi = mean_ci(curves)
    if rate:
        lo, hi = np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)
    x = np.arange(1, len(mean) + 1)
    ax.plot(x, scale * mean, label=label)
    ax.fill_between(x, scale * lo, scale * hi, alpha=alpha)


def save_figure(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def outcome_counts(run: Run, limit: int = TABLE1_EPISODES) -> dict[str, int]:
    counts = dict.fromkeys(OUTCOMES, 0)
    for episode in run.episodes[:limit]:
        counts[episode["outcome"]] += 1
    return counts


def window_successes(run: Run, window: int = WINDOW_EPISODES, limit: int = TABLE1_EPISODES) -> list[float]:
    """Success % of each ``window`` consecutive training episodes among the first ``limit`` (the last
    window shorter)."""
    won = [episode["outcome"] == "success" for episode in run.episodes[:limit]]
    return [100 * statistics.mean(won[i:i + window]) for i in range(0, len(won), window)]


def window_lines(groups: dict[str, list[Run]]) -> list[str]:
    """A row per run of more than one window: its success % in each."""
    rows = [(algo, run, window_successes(run)) for algo, runs in groups.items() for run in runs
            if len(run.episodes) > WINDOW_EPISODES]
    if not rows:
        return []
    return ["", f"Success % per {WINDOW_EPISODES} training episodes:", "", "| method | seed | per window |", "|---|---|---|",
            *(f"| {algo} | {run.seed} | {', '.join(f'{w:.0f}' for w in wins)} |" for algo, run, wins in rows)]


def expert_steps_until(run: Run, env_steps: int | None) -> int | None:
    """Expert steps in the training episodes the learner had received by ``env_steps``."""
    if env_steps is None:
        return None
    return sum(e["expert_steps"] for e in run.episodes if e["learner_env_steps"] <= env_steps)


def fig3_returns(groups: dict[str, list[Run]], out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(8, 5))
    for algo, runs in groups.items():
        curves = [moving_average(np.array([e["ret"] for e in r.episodes]), SMOOTH) for r in runs if r.episodes]
        if not curves:
            continue
        plot_band(ax, curves, f"{algo} (n={len(curves)})")
    thresholds = {r.solve_threshold for runs in groups.values() for r in runs if r.solve_threshold is not None}
    for threshold in thresholds:
        ax.axhline(threshold, color="grey", linestyle=":", linewidth=1, label=f"solved ({threshold:g})")
    ax.set(xlabel="training episode", ylabel=f"episode return (moving average of {SMOOTH})",
           title="Return during training, mean and 95 % CI across seeds")
    ax.legend()
    ax.grid(alpha=0.3)
    return save_figure(fig, out / "fig3_returns.png")


def fig4_outcomes(groups: dict[str, list[Run]], out: Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for algo, runs in groups.items():
        for ax, outcome in zip(axes, ("success", "failure")):
            curves = [moving_average(np.array([e["outcome"] == outcome for e in r.episodes], float), RATE_WINDOW)
                      for r in runs if r.episodes]
            if curves:
                plot_band(ax, curves, algo, scale=100, alpha=0.15, rate=True)
    for ax, name in zip(axes, ("success (LunarLander: landed, +100)", "failure (LunarLander: crash, −100)")):
        ax.set(xlabel="training episode", title=f"{name} rate, last {RATE_WINDOW} episodes")
        ax.grid(alpha=0.3)
        ax.legend()
    axes[0].set_ylabel("rate (%)")
    return save_figure(fig, out / "fig4_outcomes.png")


def fig5_guidance(groups: dict[str, list[Run]], out: Path) -> Path:
    fig, ax = plt.subplots(figsize=(8, 5))
    for algo, runs in groups.items():
        if algo not in METHODS or not METHODS[algo].uses_expert:
            continue
        curves = []
        for r in runs:
            if not r.episodes:
                continue
            expert = np.array([e["expert_steps"] for e in r.episodes], float)
            length = np.array([e["length"] for e in r.episodes], float)
            curves.append(moving_average(expert, RATE_WINDOW) / moving_average(length, RATE_WINDOW))
        if curves:
            plot_band(ax, curves, algo, scale=100, rate=True)
    ax.set(xlabel="training episode", ylabel=f"expert share of steps (%), last {RATE_WINDOW} episodes",
           title="Human guidance cost during training")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[1]:
        ax.legend()
    else:
        ax.text(0.5, 0.5, "no method with an expert", transform=ax.transAxes, ha="center")
    return save_figure(fig, out / "fig5_guidance.png")


@dataclasses.dataclass
class Watched:
    """One greedy episode of a method's solved agent: a frame strip and the clip of the whole episode."""

    algo: str
    run: Run
    strip: Path
    clip: Path
    caption: str


def watch_solved(groups: dict[str, list[Run]], out: Path) -> list[Watched]:
    """For each method, its first run (by seed) that kept solving weights (``checkpoints/solved.ckpt``):
    one episode of that greedy agent with the evaluator's first seed, as ``solved_<method>.gif`` and a
    strip of :data:`STILLS` frames from start to end, ``solved_<method>.png``. A run whose weights
    cannot be read is logged and passed over."""
    watched = []
    for algo, runs in groups.items():
        for run in sorted(runs, key=lambda r: r.seed):
            if not (run.path / "checkpoints" / "solved.ckpt").exists():
                continue
            try:
                played = play(run.path, "solved", 1, out / f"solved_{algo}.gif", stills=STILLS)
            except (CheckpointError, ValueError, FileNotFoundError) as exc:
                log.warning("%s: its solved agent is not shown: %s", run.path, exc)
                continue
            episode = played.episodes[0]
            solved_at = run.summary.get("solved_at_env_steps")
            caption = (f"{algo}, seed {run.seed}" + (f" (solved at {solved_at:,} env steps)" if solved_at else "")
                       + f": greedy episode of reset seed {played.seeds[0]}, return {episode.ret:.1f}, "
                       f"{episode.outcome}, {episode.length} steps")
            fig, axes = plt.subplots(1, len(played.stills), figsize=(2.6 * len(played.stills), 2.2))
            for ax, (t, image) in zip(np.atleast_1d(axes), played.stills):
                ax.imshow(image)
                ax.set_title(f"step {t}", fontsize=9)
                ax.axis("off")
            fig.suptitle(caption, fontsize=9)
            watched.append(Watched(algo, run, save_figure(fig, out / f"solved_{algo}.png"), played.out, caption))
            break
    return watched


def _median(values: list) -> str:
    """Median with "not solved" (None) counted as infinitely late."""
    if not values:
        return "-"
    middle = statistics.median([math.inf if v is None else v for v in values])
    return "not solved" if math.isinf(middle) else f"{middle:,.0f}"


def person_cost_lines(groups: dict[str, list[Run]]) -> list[str]:
    """The person's cost per method (``summary.json``'s ``human_cost``): to the solve per seed with the
    median, and over the run; runs from before the cost was counted show "-"."""
    lines = ["", "## A person's cost: steps flown, handovers (mean length), steps attended (seconds at the run's pace)", "",
             "Attended: robot-gated, flown + a reaction allowance per handover (the page's measured response "
             "latency when a person flew, else 1 s), or only the steps away where a handover came sooner after "
             "the one before (a summary written before udwer counted the gaps: the whole allowance); human-gated, "
             "the steps the expert watched (every env step while an actor's share of the expert budget lasted; a "
             "summary written before udwer counted them: every env step).",
             "",
             "| method | gate | flown to solve, per seed | median | handovers to solve (mean length) | "
             "attended to solve (s), per seed | median (s) | over the run: flown / handovers / attended (s), mean |",
             "|---|---|---|---|---|---|---|---|"]
    for algo, runs in groups.items():
        costs = [r.summary.get("human_cost") for r in runs]
        if not any(costs):
            lines.append(f"| {algo} | - | - | - | - | - | - | - |")
            continue
        known = [c for c in costs if c]
        solves = [c["to_solve"] if c else None for c in costs]
        fmt = lambda c, key: "-" if c is None else f"{c[key]:,}"  # noqa: E731
        hand = ", ".join("-" if c is None else f"{c['handovers']:,}" + (
            f" ({c['mean_handover_steps']:.0f})" if c["mean_handover_steps"] else "") for c in solves)
        run_means = [statistics.mean(c["run"][k] for c in known) for k in ("flown", "handovers", "attended_s")]
        lines.append(f"| {algo} | {known[0]['gate']} | {', '.join(fmt(c, 'flown') for c in solves)} | "
                     f"{_median([c and c['flown'] for c in solves])} | {hand} | "
                     f"{', '.join(fmt(c, 'attended_s') for c in solves)} | {_median([c and c['attended_s'] for c in solves])} | "
                     f"{run_means[0]:,.0f} / {run_means[1]:,.0f} / {run_means[2]:,.0f} |")
    return lines


def report_markdown(groups: dict[str, list[Run]], figures: list[Path], watched: Sequence[Watched] = (),
                    statistics_section: Sequence[str] = ()) -> str:
    unfinished = [f"{r.path.name} ({r.summary.get('status', 'unknown')})" for runs in groups.values() for r in runs
                  if r.summary.get("status") != "ok"]
    lines = ["# udwer study report", "",
             f"Runs: {sum(len(r) for r in groups.values())} ({', '.join(f'{a}: {len(r)}' for a, r in groups.items())}).",
             *([f"Not finished, counted up to where they stopped: {', '.join(unfinished)}."] if unfinished else []),
             "", f"## Table 1: training episode outcomes (first {TABLE1_EPISODES} episodes of each run, or all if fewer)", "",
             "LunarLander: success = win (landed), timeout = overtime, failure = lose (crash).", "",
             "| method | runs | episodes | success | timeout | failure | success % | timeout % | failure % | "
             "success % per seed | median |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for algo, runs in groups.items():
        counts = dict.fromkeys(OUTCOMES, 0)
        per_seed = []
        for run in runs:
            run_counts = outcome_counts(run)
            for k, v in run_counts.items():
                counts[k] += v
            per_seed.append(100 * run_counts["success"] / max(sum(run_counts.values()), 1))
        total = sum(counts.values())
        pct = {k: 100 * v / total if total else 0.0 for k, v in counts.items()}
        lines.append(f"| {algo} | {len(runs)} | {total} | " + " | ".join(str(counts[k]) for k in TABLE1) + " | "
                     + " | ".join(f"{pct[k]:.2f}" for k in TABLE1) + " | "
                     f"{', '.join(f'{w:.1f}' for w in per_seed)} | {statistics.median(per_seed):.1f} |")
    lines += window_lines(groups)
    lines += ["", "## Solving: greedy agent alone, full evaluation mean ≥ the env's solve threshold", "",
              "| method | env steps to solve, per seed | median | expert steps to solve, per seed | median | "
              "expert share of training | final greedy eval (mean ± std) | wall time (s, mean) |",
              "|---|---|---|---|---|---|---|---|"]
    for algo, runs in groups.items():
        solved = [r.summary["solved_at_env_steps"] for r in runs]
        expert = [expert_steps_until(r, s) for r, s in zip(runs, solved)]
        finals = [r.summary["final_eval"] for r in runs if r.summary.get("final_eval")]
        final_txt = ", ".join(f"{f['mean_return']:.0f} ± {f['std_return']:.0f}" for f in finals) or "-"
        share = statistics.mean(r.summary["expert_share"] for r in runs)
        fmt = lambda v: "-" if v is None else f"{v:,}"  # noqa: E731
        lines.append(f"| {algo} | {', '.join(fmt(s) for s in solved)} | {_median(solved)} | "
                     f"{', '.join(fmt(e) for e in expert)} | {_median(expert)} | {100 * share:.1f} % | {final_txt} | "
                     f"{statistics.mean(r.summary['wall_seconds'] for r in runs):.0f} |")
    lines += person_cost_lines(groups)
    lines += ["", *statistics_section]
    lines += ["", "Seeds: " + "; ".join(f"{a}: {', '.join(str(r.seed) for r in runs)}" for a, runs in groups.items()),
              "", "## Figures", ""]
    lines += [f"![{p.stem}]({p.name})" for p in figures]
    lines += ["", "## The solved agent", ""]
    shown = {w.algo: w for w in watched}
    for algo in groups:
        w = shown.get(algo)
        lines += ([f"![solved {algo}]({w.strip.name})", "",
                   f"{w.caption}; the whole episode: [{w.clip.name}]({w.clip.name})", ""] if w else
                  [f"{algo}: no run kept solving weights (checkpoints/solved.ckpt).", ""])
    return "\n".join(lines).rstrip("\n") + "\n"


def write_report(paths: list[Path], out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    groups = by_algo(find_runs(paths))
    figures = [*headline_figures(groups, out), fig3_returns(groups, out), fig4_outcomes(groups, out),
               fig5_guidance(groups, out)]
    path = out / "report.md"
    path.write_text(report_markdown(groups, figures, watch_solved(groups, out), write_statistics(groups, out)))
    return path
