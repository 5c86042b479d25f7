"""Training curves as PNG files, drawn from a run's metrics.jsonl."""

import dataclasses

import matplotlib

matplotlib.use("Agg")  # No display on training machines.
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from jaxclip.fileio import atomic_path  # noqa: E402


@dataclasses.dataclass
class Panel:
    """One subplot: each of ``keys`` (a field of the metric records) as a line over epochs."""

    title: str
    records: list[dict]
    keys: list[str]
    ylabel: str
    # For losses that fall by orders of magnitude, like the prior's KL.
    log_y: bool = False
    # Dashed horizontal lines, label -> height: what a random model scores, say.
    references: dict[str, float] = dataclasses.field(default_factory=dict)


def plot_curves(panels: list[Panel], path, columns: int = 2) -> None:
    rows = -(-len(panels) // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(6 * columns, 4 * rows), squeeze=False)
    for axis in axes.flat[len(panels) :]:
        axis.set_visible(False)
    for axis, panel in zip(axes.flat, panels, strict=False):
        if panel.log_y:
            axis.set_yscale("log")
        for key in panel.keys:
            points = [(r["epoch"], r[key]) for r in panel.records if key in r]
            if points:
                axis.plot(*zip(*points, strict=True), marker=".", label=key)
        for (label, height), colour in zip(
            panel.references.items(), ("grey", "black"), strict=False
        ):
            axis.axhline(height, linestyle="--", linewidth=1, color=colour, label=label)
        axis.set_title(panel.title)
        axis.set_xlabel("epoch")
        axis.set_ylabel(panel.ylabel)
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))
        axis.grid(alpha=0.3)
        axis.legend(fontsize="small")
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=110)
    plt.close(figure)
