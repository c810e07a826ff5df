"""The plots of a run, each a PNG of a fixed size, written atomically through matplotlib's object
API and the Agg canvas (never pyplot: importing this module leaves the global backend alone).

    plot_timeline(path, episodes, results)          task return vs training episodes, paper Figs 3/4
    plot_behaviour_map(path, episodes, descriptors)  the snapshots' behaviours on two PCA axes
    plot_learning_curves(path, {label: runs})       evaluation return vs env steps, paper Fig 5
    main(argv)                                      `python -m common plot-curves | plot-timeline`

Smoothing, used for every plot: `exponential_smooth(y, sigma)` is a two-sided exponential
(Laplace) kernel in index units, s_i = sum_j w_ij y_j / sum_j w_ij with w_ij = exp(-|i - j| / sigma),
the sums running over the valid (non-NaN) points only, so edges are not pulled towards zero. It is
computed exactly in O(N) as a forward plus a backward exponential moving average. Being symmetric,
it does not shift the curve in time as a causal EMA would. Every caption states the smoothing.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np
import tyro

from common.behaviour import pca_2d
from common.io import (
    BEHAVIOUR_CSV,
    TIMELINE_CSV,
    TIMELINE_PNG,
    atomic_write_bytes,
    atomic_write_text,
    csv_value,
    read_behaviour_csv,
    read_learning_curve_csv,
    read_timeline_csv,
)

SMOOTHING_SIGMA = 1.5
"""Default smoothing scale (index units) of every plot, the paper's sigma."""

PLOT_DPI = 100
TIMELINE_PANEL_INCHES = (4.0, 3.2)
"""Size of one task panel of a timeline; the figure is `ncols x nrows` panels (`timeline_png_size`)."""
TIMELINE_MAX_COLS = 3
LEARNING_CURVE_INCHES = (7.0, 4.5)
"""Fixed size of the learning-curve figure: 700 x 450 pixels at PLOT_DPI."""


def exponential_smooth(values: Sequence[float] | np.ndarray, sigma: float = SMOOTHING_SIGMA) -> np.ndarray:
    """Two-sided exponential-kernel smoothing of a 1-D series, in index units.

        s_i = sum_j exp(-|i - j| / sigma) y_j  /  sum_j exp(-|i - j| / sigma)

    where both sums run over the finite entries of `values` only (NaNs get weight 0 and are
    filled by their neighbours; the normalisation keeps the edges unbiased). sigma <= 0 returns
    a copy. Computed exactly in O(N): with a = exp(-1/sigma), the forward sum F_i = y_i + a F_{i-1}
    and the backward sum B_i = y_i + a B_{i+1} give sum_j a^|i-j| y_j = F_i + B_i - y_i.
    """
    y = np.asarray(values, dtype=np.float64)
    if y.ndim != 1:
        raise ValueError(f"exponential_smooth takes a 1-D series, got shape {y.shape}")
    if sigma <= 0 or y.size == 0:
        return y.copy()
    a = math.exp(-1.0 / sigma)
    valid = np.isfinite(y)
    w = valid.astype(np.float64)
    x = np.where(valid, y, 0.0)

    def two_sided(v):
        fwd, bwd = np.empty_like(v), np.empty_like(v)
        acc = 0.0
        for i in range(v.size):
            acc = v[i] + a * acc
            fwd[i] = acc
        acc = 0.0
        for i in range(v.size - 1, -1, -1):
            acc = v[i] + a * acc
            bwd[i] = acc
        return fwd + bwd - v

    num, den = two_sided(x), two_sided(w)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def smoothing_label(sigma: float, unit: str = "points") -> str:
    """The caption text that states the smoothing of a plot (`unit`: what one index step is)."""
    if sigma <= 0:
        return "unsmoothed"
    return f"smoothed with a two-sided exponential kernel exp(-|i-j|/σ), σ = {sigma:g} {unit}"


def _timeline_tasks(results: Mapping[str, Any]) -> list[str]:
    return [k[: -len("_mean")] for k in results if k.endswith("_mean") and k != "length_mean"]


def timeline_png_size(num_tasks: int) -> tuple[int, int]:
    """(width, height) in pixels of `plot_timeline`'s PNG for `num_tasks` panels."""
    ncols = min(num_tasks, TIMELINE_MAX_COLS)
    nrows = math.ceil(num_tasks / TIMELINE_MAX_COLS)
    return (round(TIMELINE_PANEL_INCHES[0] * ncols * PLOT_DPI), round(TIMELINE_PANEL_INCHES[1] * nrows * PLOT_DPI))


def _new_figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=PLOT_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save_png(fig, path: str | os.PathLike) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=PLOT_DPI)  # no bbox_inches="tight": the size stays fixed
    atomic_write_bytes(path, buf.getvalue())


def plot_timeline(
    path: str | os.PathLike,
    episodes: Sequence[int],
    results: Mapping[str, np.ndarray],
    tasks: Sequence[str] | None = None,
    title: str = "",
    sigma: float = SMOOTHING_SIGMA,
    phases: Sequence[int] | None = None,
) -> None:
    """PNG of task return vs. training episodes, one panel per task (paper Figs 3/4).

    Each panel: the raw per-snapshot mean (thin, faint), the smoothed mean (line) and a band of
    +- the smoothed std over rollouts, smoothed with `exponential_smooth(., sigma)` over snapshot
    indices; the smoothing is stated in the caption. `tasks` defaults to every task in `results`.
    `phases` (one id per snapshot, `segment_phases`) shades the behaviour phases behind the curves,
    alternately light and darker grey and numbered, each band reaching halfway to the neighbouring
    snapshots. Size: `timeline_png_size(len(tasks))` pixels, at most 3 panels per row. Atomic.
    """
    tasks = list(_timeline_tasks(results) if tasks is None else tasks)
    if not tasks:
        raise ValueError("no tasks to plot")
    episodes = np.asarray(episodes, dtype=np.float64)
    order = np.argsort(episodes, kind="stable")
    episodes = episodes[order]
    num_rollouts = next((np.shape(results[f"{t}_returns"])[1] for t in tasks if f"{t}_returns" in results), None)
    bands = []  # (first episode, last episode, phase id) of each behaviour phase
    if phases is not None:
        phases = np.asarray(phases)[order]
        edges = np.concatenate([episodes[:1], (episodes[1:] + episodes[:-1]) / 2, episodes[-1:]])
        starts = np.flatnonzero(np.concatenate([[True], phases[1:] != phases[:-1]]))
        bands = [(edges[a], edges[b], phases[a]) for a, b in zip(starts, [*starts[1:], len(phases)])]
    ncols = min(len(tasks), TIMELINE_MAX_COLS)
    nrows = math.ceil(len(tasks) / TIMELINE_MAX_COLS)
    fig = _new_figure(TIMELINE_PANEL_INCHES[0] * ncols, TIMELINE_PANEL_INCHES[1] * nrows)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        mean = np.asarray(results[f"{task}_mean"], dtype=np.float64)[order]
        std = np.asarray(results.get(f"{task}_std", np.zeros_like(mean)), dtype=np.float64)[order]
        smooth_mean, smooth_std = exponential_smooth(mean, sigma), exponential_smooth(std, sigma)
        ax.plot(episodes, mean, color="C0", alpha=0.25, linewidth=0.8, label="mean (raw)")
        ax.plot(episodes, smooth_mean, color="C0", linewidth=1.8, label="mean (smoothed)")
        ax.fill_between(
            episodes, smooth_mean - smooth_std, smooth_mean + smooth_std, color="C0", alpha=0.2, label="± std"
        )
        for b, (lo, hi, phase) in enumerate(bands):
            ax.axvspan(lo, hi, color="0.5", alpha=0.08 if b % 2 == 0 else 0.2, linewidth=0, zorder=0)
            ax.text(
                (lo + hi) / 2,
                0.98,
                str(phase),
                transform=ax.get_xaxis_transform(),
                ha="center",
                va="top",
                fontsize="x-small",
                color="0.35",
            )
        ax.set_title(task)
        ax.set_xlabel("training episodes")
        ax.set_ylabel("episode return")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(tasks) :]:
        ax.set_visible(False)
    axes.flat[0].legend(loc="best", fontsize="small")
    rollouts = f"{num_rollouts} rollouts" if num_rollouts else "rollouts"
    fig.suptitle(
        (title + "\n" if title else "")
        + f"mean ± std over {rollouts} (policy mean); {smoothing_label(sigma, 'snapshots')}"
        + ("\ngrey bands: behaviour phases, numbered (behaviour.csv)" if bands else ""),
        fontsize="small",
    )
    _save_png(fig, path)


BEHAVIOUR_MAP_INCHES = (6.0, 5.0)
"""Fixed size of the behaviour map: 600 x 500 pixels at PLOT_DPI."""


def plot_behaviour_map(
    path: str | os.PathLike,
    episodes: Sequence[int],
    descriptors: np.ndarray,
    results: Mapping[str, np.ndarray] | None = None,
    tasks: Sequence[str] = (),
    title: str = "",
) -> None:
    """PNG of every snapshot's behaviour descriptor on the first two principal axes (`pca_2d`),
    coloured by training episode and joined in training order, with a star on the snapshot of the
    highest `{task}_mean` of `results` for each of `tasks`. `BEHAVIOUR_MAP_INCHES` x PLOT_DPI. Atomic."""
    coords, explained = pca_2d(descriptors)
    episodes = np.asarray(episodes, np.float64)
    fig = _new_figure(*BEHAVIOUR_MAP_INCHES)
    ax = fig.subplots()
    ax.plot(coords[:, 0], coords[:, 1], color="0.6", linewidth=0.6, zorder=1)
    points = ax.scatter(coords[:, 0], coords[:, 1], c=episodes, cmap="viridis", s=18, zorder=2)
    fig.colorbar(points, ax=ax, label="training episodes")
    for n, task in enumerate(tasks):  # each star smaller than the last: stars on one snapshot nest
        i = int(np.nanargmax(results[f"{task}_mean"]))
        ax.scatter(
            coords[i, 0],
            coords[i, 1],
            marker="*",
            s=320 * 0.7**n,
            color=f"C{(n + 1) % 10}",
            edgecolor="black",
            zorder=3 + n,
            label=f"best {task}: episode {int(episodes[i])}",
        )
    if tasks:
        ax.legend(loc="best", fontsize="small")
    ax.set_xlabel(f"PC 1 ({100 * explained[0]:.0f}% of the variance)")
    ax.set_ylabel(f"PC 2 ({100 * explained[1]:.0f}% of the variance)")
    ax.grid(alpha=0.3)
    ax.set_title(
        (title + "\n" if title else "") + f"behaviour descriptors of {len(episodes)} snapshots "
        "(z-scored, PCA); the line joins them in training order",
        fontsize="small",
    )
    _save_png(fig, path)


def aggregate_runs(
    curves: Sequence[Mapping[str, np.ndarray]], x: str = "env_steps", sigma: float = SMOOTHING_SIGMA
) -> dict[str, np.ndarray]:
    """Mean and std over seeds of `eval_return_mean` on a common x grid, then smoothed.

    Grid: if every run has the same x values, those; otherwise 200 evenly spaced points over the
    x range that ALL runs cover (runs are linearly interpolated onto it; no extrapolation). Then
    mean and population std across runs at each grid point, and both smoothed with
    `exponential_smooth(., sigma)` over grid indices. With a single run the band is that run's own
    `eval_return_std` (spread over evaluation episodes) instead, and "band" says which.
    Returns {"x", "mean", "std", "raw_mean", "num_runs", "band"}.
    """
    if not curves:
        raise ValueError("no runs to aggregate")
    xs = [np.asarray(c[x], dtype=np.float64) for c in curves]
    for xi in xs:
        if xi.size == 0:
            raise ValueError("a run has no evaluation rows")
        if np.any(np.diff(xi) < 0):
            raise ValueError(f"{x} must be non-decreasing within a run")
    if all(xi.shape == xs[0].shape and np.array_equal(xi, xs[0]) for xi in xs):
        grid = xs[0]
        ys = np.stack([np.asarray(c["eval_return_mean"], dtype=np.float64) for c in curves])
        stds = np.stack([np.asarray(c["eval_return_std"], dtype=np.float64) for c in curves])
    else:
        lo, hi = max(xi[0] for xi in xs), min(xi[-1] for xi in xs)
        if lo > hi:
            raise ValueError(f"the runs' {x} ranges do not overlap")
        grid = np.linspace(lo, hi, 200) if hi > lo else np.array([lo])
        ys = np.stack([np.interp(grid, xi, c["eval_return_mean"]) for xi, c in zip(xs, curves)])
        stds = np.stack([np.interp(grid, xi, c["eval_return_std"]) for xi, c in zip(xs, curves)])
    raw_mean = ys.mean(axis=0)
    spread, band = (ys.std(axis=0), "std over seeds") if len(curves) > 1 else (stds[0], "std over eval episodes")
    return {
        "x": grid,
        "mean": exponential_smooth(raw_mean, sigma),
        "std": exponential_smooth(spread, sigma),
        "raw_mean": raw_mean,
        "num_runs": np.asarray(len(curves)),
        "band": np.asarray(band),
    }


def plot_learning_curves(
    path: str | os.PathLike,
    runs_by_label: Mapping[str, Sequence[str | os.PathLike]],
    x: str = "env_steps",
    sigma: float = SMOOTHING_SIGMA,
    title: str = "",
    table_path: str | os.PathLike | None = None,
) -> dict[str, dict[str, np.ndarray]]:
    """One figure, one line per label (e.g. RHPO early/mid/late/none and SAC-X), paper Fig 5.

    `runs_by_label` maps a label to its runs (seeds): learning-curve CSVs or run directories
    holding `learning_curve.csv`. Each label is `aggregate_runs(..., x, sigma)`: smoothed mean
    line and +- std band. `x` is "env_steps" or "episodes". The PNG is `LEARNING_CURVE_INCHES` x
    `PLOT_DPI` = 700 x 450 pixels; `table_path` also writes the plotted numbers as CSV (label, x,
    mean, std, raw_mean, num_runs). Both atomic. Returns {label: aggregate}.
    """
    if x not in ("env_steps", "episodes"):
        raise ValueError(f"x must be 'env_steps' or 'episodes', got {x!r}")
    if not runs_by_label:
        raise ValueError("no labels to plot")
    aggregates = {}
    for label, runs in runs_by_label.items():
        if not runs:
            raise ValueError(f"label {label!r} has no runs")
        aggregates[label] = aggregate_runs([read_learning_curve_csv(r) for r in runs], x, sigma)

    fig = _new_figure(*LEARNING_CURVE_INCHES)
    ax = fig.subplots()
    for i, (label, agg) in enumerate(aggregates.items()):
        color = f"C{i % 10}"
        n = int(agg["num_runs"])
        ax.plot(agg["x"], agg["mean"], color=color, linewidth=1.8, label=f"{label} (n={n}, band: {agg['band']})")
        ax.fill_between(agg["x"], agg["mean"] - agg["std"], agg["mean"] + agg["std"], color=color, alpha=0.18)
    ax.set_xlabel("environment steps" if x == "env_steps" else "episodes")
    ax.set_ylabel("evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(
        (title + "\n" if title else "") + f"mean ± std; {smoothing_label(sigma, 'evaluation points')}", fontsize="small"
    )
    _save_png(fig, path)

    if table_path is not None:
        header = ["label", "x", "mean", "std", "raw_mean", "num_runs"]
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(header)
        for label, agg in aggregates.items():
            for xv, m, s, r in zip(agg["x"], agg["mean"], agg["std"], agg["raw_mean"]):
                writer.writerow([label, csv_value(xv), csv_value(m), csv_value(s), csv_value(r), int(agg["num_runs"])])
        atomic_write_text(table_path, buf.getvalue())
    return aggregates


@dataclasses.dataclass
class PlotCurves:
    """Plot learning curves of several labelled groups of runs into one figure (paper Fig 5)."""

    runs: tyro.conf.Positional[tuple[str, ...]]
    """LABEL=RUN[,RUN...] groups; a RUN is a run directory (with learning_curve.csv) or a CSV."""
    out: str = "learning_curves.png"
    """Output PNG; the plotted numbers go to the same name with .csv."""
    x: Literal["env_steps", "episodes"] = "env_steps"
    """x axis: env_steps or episodes."""
    sigma: float = SMOOTHING_SIGMA
    """Smoothing scale in evaluation points (0 = none)."""
    title: str = ""


@dataclasses.dataclass
class PlotTimeline:
    """Re-plot an emergence timeline from its CSV (paper Figs 3/4), with the behaviour phases of a
    behaviour.csv beside it (of the same snapshots) as bands."""

    csv: tyro.conf.Positional[str]
    """A timeline CSV, or a run directory holding timeline.csv."""
    out: str = ""
    """Output PNG; default: timeline.png next to the CSV."""
    tasks: tuple[str, ...] = ()
    """Tasks to plot; default: all in the CSV."""
    sigma: float = SMOOTHING_SIGMA
    title: str = ""


def parse_run_groups(specs: Sequence[str]) -> dict[str, list[str]]:
    """{"early": ["runs/a", "runs/b"]} from ["early=runs/a,runs/b"]; a label may repeat to add runs."""
    groups: dict[str, list[str]] = {}
    for spec in specs:
        label, sep, runs = spec.partition("=")
        if not sep or not label or not runs:
            raise ValueError(f"run group {spec!r} must look like LABEL=RUN[,RUN...]")
        groups.setdefault(label, []).extend(r for r in runs.split(",") if r)
    return groups


def main(argv: Sequence[str] | None = None) -> None:
    """`python -m common plot-curves ...` / `python -m common plot-timeline ...` (see --help)."""
    args = tyro.extras.subcommand_cli_from_dict(
        {"plot-curves": PlotCurves, "plot-timeline": PlotTimeline},
        args=argv,
        description="Plots of selmo-mjx runs.",
    )
    if isinstance(args, PlotCurves):
        groups = parse_run_groups(args.runs)
        table = str(Path(args.out).with_suffix(".csv"))
        plot_learning_curves(args.out, groups, x=args.x, sigma=args.sigma, title=args.title, table_path=table)
        print(f"wrote {args.out} and {table}")
    else:
        src = Path(args.csv)
        src = src / TIMELINE_CSV if src.is_dir() else src
        out = args.out or str(src.with_name(TIMELINE_PNG))
        episodes, results = read_timeline_csv(src)
        behaviour = src.with_name(BEHAVIOUR_CSV)
        table = read_behaviour_csv(behaviour) if behaviour.exists() else None
        phases = table.phases if table is not None and np.array_equal(table.episodes, episodes) else None
        plot_timeline(
            out, episodes, results, tasks=list(args.tasks) or None, title=args.title, sigma=args.sigma, phases=phases
        )
        print(f"wrote {out}")
