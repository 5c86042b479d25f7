"""The paper's Figure 4 view of rollouts: per task, the 10th/50th/90th percentiles of the task
score over seeds, one bar per prompt modality (audio, text, visual)."""

from collections import defaultdict

import matplotlib
import numpy as np

matplotlib.use("Agg")  # No display where rollouts run.
import matplotlib.pyplot as plt  # noqa: E402

from jaxclip.fileio import atomic_path  # noqa: E402


def plot_summary(rows: list[dict], path) -> None:
    scores = defaultdict(list)
    for row in rows:
        if row.get("task_score") is not None:
            scores[(row["task"], row["modality"])].append(float(row["task_score"]))
    tasks = sorted({task for task, _ in scores})
    modalities = sorted({modality for _, modality in scores})
    figure, axis = plt.subplots(figsize=(max(6, 1.6 * len(tasks) * max(1, len(modalities))), 4))
    width = 0.8 / max(1, len(modalities))
    for m, modality in enumerate(modalities):
        for t, task in enumerate(tasks):
            values = scores.get((task, modality))
            if not values:
                continue
            p10, p50, p90 = np.percentile(values, [10, 50, 90])
            x = t + (m - (len(modalities) - 1) / 2) * width
            axis.bar(x, p50, width * 0.9, color=f"C{m}", label=modality if t == 0 else None)
            axis.errorbar(x, p50, yerr=[[p50 - p10], [p90 - p50]], color="black", capsize=3)
    axis.set_xticks(range(len(tasks)), tasks, rotation=20)
    axis.set_ylabel("items collected (running max)")
    axis.set_title("rollouts: median, 10th-90th percentile over seeds")
    if modalities:
        axis.legend(title="prompt")
    axis.grid(axis="y", alpha=0.3)
    figure.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        figure.savefig(tmp, format="png", dpi=110)
    plt.close(figure)
