"""Training curves as PNG files, drawn from a run's metrics.jsonl."""

import matplotlib

matplotlib.use("Agg")  # No display on training machines.
import matplotlib.pyplot as plt  # noqa: E402

from jaxclip.fileio import atomic_path  # noqa: E402


def plot_curves(panels: list[tuple], path, columns: int = 2) -> None:
    """One subplot per panel ``(title, metric records, keys[, log_y])``; each key is a line
    over epochs. ``log_y`` suits losses that fall by orders of magnitude, like the prior's KL."""
    rows = -(-len(panels) // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(6 * columns, 4 * rows), squeeze=False)
    for axis in axes.flat[len(panels) :]:
        axis.set_visible(False)
    for axis, (title, records, keys, *log_y) in zip(axes.flat, panels, strict=False):
        if log_y and log_y[0]:
            axis.set_yscale("log")
        for key in keys:
            points = [(r["epoch"], r[key]) for r in records if key in r]
            if points:
                axis.plot(*zip(*points, strict=True), marker=".", label=key)
        axis.set_title(title)
        axis.set_xlabel("epoch")
        axis.grid(alpha=0.3)
        axis.legend()
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=110)
    plt.close(figure)
