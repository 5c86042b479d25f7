"""``sweep.png``: each trial's validation curve (a pruned trial's ends where it stopped, marked
with a cross), and the best metric over the first two axes of a grid, or, for a search, over
its first searched setting with its pruned trials hollow."""

import math

import matplotlib
import numpy as np

matplotlib.use("Agg")  # No display where sweeps run.
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from jaxclip.fileio import atomic_path  # noqa: E402

LINE_STYLES = ("-", "--", ":", "-.")
MARKERS = ("o", "s", "^", "v", "D", "x")
MAX_LEGEND_TRIALS = 16  # Past this a legend hides the curves; results.csv names every trial.


def plot_sweep(
    path, rows: list[dict], axes: list[str], metrics: dict[str, list[dict]], space=None
) -> None:
    """``space``: a search's distributions by setting (``[search]``), for its summary."""
    curve_key = (
        "val_loss" if any("val_loss" in r for m in metrics.values() for r in m) else ("train_loss")
    )
    best_key = f"best_{curve_key}"
    settings = {
        row["trial"]: ", ".join(f"{axis}={cell_text(row[axis])}" for axis in axes) for row in rows
    }
    statuses = {row["trial"]: row.get("status") for row in rows}
    figure, (curves, summary) = plt.subplots(1, 2, figsize=(14, 5))
    for number, (name, records) in enumerate(metrics.items()):
        points = [(r["epoch"], r[curve_key]) for r in records if curve_key in r]
        if points:
            # Colour, dash and marker vary, and each later trial is drawn thinner and smaller
            # than the one before, so a trial whose curve another covers still shows around it.
            curves.plot(
                *zip(*points, strict=True),
                linestyle=LINE_STYLES[number % len(LINE_STYLES)],
                linewidth=max(1.0, 3.5 - 0.5 * number),
                marker=MARKERS[number % len(MARKERS)],
                markersize=max(3.0, 10.0 - 1.5 * number),
                fillstyle="none" if number % 2 else "full",
                label=settings.get(name, name),
            )
            if statuses.get(name) == "pruned":
                curves.plot(*points[-1], marker="x", color="black", markersize=9, zorder=3)
    curves.set_title(f"{curve_key} per trial")
    curves.set_xlabel("epoch")
    curves.set_ylabel(curve_key)
    curves.xaxis.set_major_locator(MaxNLocator(integer=True))
    curves.grid(alpha=0.3)
    if len(metrics) <= MAX_LEGEND_TRIALS and curves.lines:  # No line: every trial stopped at 1.
        curves.legend(fontsize="small")
    pruned = sum(1 for status in statuses.values() if status == "pruned")
    if pruned:
        curves.set_title(f"{curve_key} per trial ({pruned} pruned: x where each stopped)")
    if space is not None:
        _scatter(summary, rows, axes[0], best_key, "log_uniform" in space[axes[0]])
    elif len(axes) >= 2:
        _heatmap(summary, rows, axes[0], axes[1], best_key, figure)
    else:
        _bars(summary, rows, axes[0], best_key)
    figure.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        figure.savefig(tmp, format="png", dpi=110)
    plt.close(figure)


def _heatmap(axis, rows, x_axis: str, y_axis: str, key: str, figure) -> None:
    xs = sorted({r[x_axis] for r in rows}, key=_order)
    ys = sorted({r[y_axis] for r in rows}, key=_order)
    grid = np.full((len(ys), len(xs)), np.nan)
    for row in rows:  # Trials that differ in later axes share a cell: it shows their best.
        value = row.get(key)
        if value is None or not math.isfinite(value):
            continue
        cell = (ys.index(row[y_axis]), xs.index(row[x_axis]))
        grid[cell] = value if np.isnan(grid[cell]) else min(grid[cell], value)
    image = axis.imshow(grid, cmap="viridis_r", aspect="auto")
    finite = grid[np.isfinite(grid)]
    low, high = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
    axis.set_xticks(range(len(xs)), [str(x) for x in xs])
    axis.set_yticks(range(len(ys)), [str(y) for y in ys])
    axis.set_xlabel(x_axis)
    axis.set_ylabel(y_axis)
    for (i, j), value in np.ndenumerate(grid):
        if not np.isnan(value):
            # viridis_r is light at its low end: dark text there, light text on the dark cells.
            light_cell = high == low or (value - low) / (high - low) < 0.5
            colour = "black" if light_cell else "white"
            axis.text(j, i, f"{value:.4g}", ha="center", va="center", color=colour, fontsize=10)
    axis.set_title(f"{key} (lower is better)")
    figure.colorbar(image, ax=axis, label=key)


def _bars(axis, rows, x_axis: str, key: str) -> None:
    pairs = sorted(((r[x_axis], r.get(key)) for r in rows), key=lambda p: _order(p[0]))
    labels = [str(x) for x, _ in pairs]
    values = [v if v is not None else np.nan for _, v in pairs]
    axis.bar(range(len(values)), values)
    axis.set_xticks(range(len(values)), labels)
    axis.set_xlabel(x_axis)
    axis.set_title(f"{key} (lower is better)")
    axis.grid(axis="y", alpha=0.3)


def _scatter(axis, rows, x_axis: str, key: str, log: bool) -> None:
    """The best metric of each trial against its value of ``x_axis``; pruned trials hollow."""
    for pruned, label in ((False, "trained out"), (True, "pruned")):
        chosen = [
            r for r in rows if (r.get("status") == "pruned") == pruned and r.get(key) is not None
        ]
        if chosen:
            axis.scatter(
                [r[x_axis] for r in chosen],
                [r[key] for r in chosen],
                facecolors="none" if pruned else "tab:blue",
                edgecolors="tab:blue",
                label=f"{label} ({len(chosen)})",
            )
    if log:
        axis.set_xscale("log")
    axis.set_xlabel(x_axis)
    axis.set_title(f"{key} (lower is better)")
    axis.grid(alpha=0.3)
    if axis.collections:
        axis.legend(fontsize="small")


def cell_text(value) -> str:
    """A setting's or a metric's value as the tables and legends show it."""
    if value is None:
        return "-"
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def _order(value):
    return (0, value) if isinstance(value, int | float) else (1, str(value))
