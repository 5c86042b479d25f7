"""Training curves as PNG files, drawn from a run's metrics.jsonl."""

import matplotlib

matplotlib.use("Agg")  # No display on training machines.
import matplotlib.pyplot as plt  # noqa: E402

from jaxclip.fileio import atomic_path  # noqa: E402


def plot_curves(panels: list[tuple[str, list[dict], list[str]]], path) -> None:
    """One subplot per panel ``(title, metric records, keys)``; each key is a line over epochs."""
    figure, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False)
    for axis, (title, records, keys) in zip(axes[0], panels, strict=True):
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
