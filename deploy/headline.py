"""The picture a user looks at first: greedy return against the expert steps flown to get it, one line
per method (the IQM across seeds) in its 95 % stratified-bootstrap band (``deploy.stats``).

Each evaluation in a run's ``evals.jsonl`` is a point: the expert steps flown in the training episodes
the learner had received by the evaluation's env steps and the evaluation's mean greedy return (a
screen of a few episodes or a full evaluation); a seed's curve at ``x`` is the return of its last
evaluation with at most ``x`` steps flown (``comparison.eval_curve`` and ``value_at``). A method's line
runs from where every seed has an evaluation to the most any of its seeds flew, and a dot marks each
seed's last evaluation on its curve (with ``eval.deliver = "best"``, its last weights'; the final one
replays the best weights and is no point of the curve). A method that asks no expert flies nothing: a
dashed level at its final greedy IQM, in its band.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from deploy import stats  # noqa: E402
from deploy.comparison import env_of, eval_curve, final_return, uses_expert, value_at  # noqa: E402

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from deploy.report import Run

GRID = 200
"""Points along the expert-steps axis of each line."""
BAND_REPS = 2_000
"""Bootstrap resamples per point of a band (the tables' intervals take ``stats.REPS``)."""
FIGURE = "return_by_flown.png"


def iqm_band(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM and 95 % interval across the rows (seeds) of ``values``, column by column."""
    lo, hi = stats.bootstrap_band(values, reps=BAND_REPS)
    return np.asarray(stats.iqm(values, axis=0)), lo, hi


def plot_method(ax: Axes, algo: str, curves: list[tuple[np.ndarray, np.ndarray]], color: str = "C0") -> None:
    top = max(float(flown[-1]) for flown, _ in curves)
    start = max(float(flown[0]) for flown, _ in curves)
    grid = np.linspace(start, top, GRID) if top > start else np.array([start])
    mean, lo, hi = iqm_band(np.stack([value_at(c, grid) for c in curves]))
    ax.plot(grid, mean, label=f"{algo} (n={len(curves)})", drawstyle="steps-post", color=color)
    ax.fill_between(grid, lo, hi, alpha=0.2, color=color, step="post")
    ax.scatter([flown[-1] for flown, _ in curves], [returns[-1] for _, returns in curves], color=color, s=18, zorder=3)


def plot_without_expert(ax: Axes, algo: str, finals: list[float], color: str) -> None:
    level = float(stats.iqm(finals))
    lo, hi = stats.bootstrap_ci(finals, reps=BAND_REPS)
    ax.axhline(level, linestyle="--", color=color, label=f"{algo} (no expert; final greedy, n={len(finals)})")
    ax.axhspan(lo, hi, alpha=0.08, color=color)


def headline_figures(groups: dict[str, list[Run]], out: Path) -> list[Path]:
    """The figure in ``out``, one per env when the runs are of several (their returns never share axes)."""
    envs = sorted({env_of(r) for runs in groups.values() for r in runs})
    if len(envs) == 1:
        return [return_by_flown(groups, out / FIGURE)]
    return [return_by_flown({algo: [r for r in runs if env_of(r) == env] for algo, runs in groups.items()},
                            out / FIGURE.replace(".png", f"_{env}.png")) for env in envs]


def return_by_flown(groups: dict[str, list[Run]], path: Path) -> Path:
    """Draw the figure into ``path``."""
    fig, ax = plt.subplots(figsize=(9, 5.5))
    paces = set()
    for i, (algo, runs) in enumerate(groups.items()):
        if runs and not uses_expert(runs[0]):
            finals = [v.value for r in runs if (v := final_return(r)) is not None]
            if finals:
                plot_without_expert(ax, algo, finals, f"C{i}")
            continue
        curves = [c for r in runs if (c := eval_curve(r)) is not None]
        if curves:
            plot_method(ax, algo, curves, f"C{i}")
        paces |= {r.summary["human_cost"]["pace_hz"] for r in runs if r.summary.get("human_cost")}
    for threshold in sorted({r.solve_threshold for runs in groups.values() for r in runs if r.solve_threshold is not None}):
        ax.axhline(threshold, color="grey", linestyle=":", linewidth=1, label=f"solved ({threshold:g})")
    if len(paces) == 1:
        pace = paces.pop()
        top = ax.secondary_xaxis("top", functions=(lambda x: x / pace, lambda s: s * pace))
        top.set_xlabel(f"seconds of a person's flying at {pace:g} Hz")
    ax.set(xlabel="expert steps flown", ylabel="greedy return (evaluation mean)",
           title="Greedy return against expert steps flown\n"
                 "line: IQM across seeds; band: its 95 % bootstrap CI; dot: a seed's last evaluation")
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
