"""The report's pictures, each written atomically: a window's strip of frames, a goal's
histogram of cosines, the goals' cosine heat map and the 2-D map of the windows."""

import matplotlib
import numpy as np

matplotlib.use("Agg")  # Reports are written where no display is.
import matplotlib.pyplot as plt  # noqa: E402

from jaxclip.fileio import atomic_path  # noqa: E402
from policy_bridge.inspect.neighbours import HISTOGRAM_BINS  # noqa: E402

STRIP_GAP = 4  # White pixels between a strip's frames.
JPEG_QUALITY = 88


def strip_image(frames: list[np.ndarray]) -> np.ndarray:
    """(H, n·W + (n-1)·gap, 3) uint8: the frames side by side, white between them."""
    height = frames[0].shape[0]
    gap = np.full((height, STRIP_GAP, 3), 255, np.uint8)
    parts = [part for frame in frames for part in (frame, gap)][:-1]
    return np.concatenate(parts, axis=1)


def write_strip(path, frames: list[np.ndarray]) -> None:
    import cv2

    bgr = cv2.cvtColor(strip_image(frames), cv2.COLOR_RGB2BGR)
    ok, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the strip")
    with atomic_path(path, suffix=".jpg") as tmp:
        tmp.write_bytes(encoded.tobytes())


def _save(figure, path) -> None:
    with atomic_path(path, suffix=".png") as tmp:
        figure.savefig(tmp, format="png", dpi=100)
    plt.close(figure)


def write_histogram(path, counts: np.ndarray, top_cosines: np.ndarray, label: str) -> None:
    """The goal's cosines to every window, the top-k marked by a line each."""
    figure, axis = plt.subplots(figsize=(5.2, 2.2))
    edges = HISTOGRAM_BINS
    axis.stairs(counts, edges, fill=True, color="C0", alpha=0.6)
    for value in top_cosines:
        axis.axvline(value, color="C3", linewidth=0.8, alpha=0.8)
    axis.set_xlim(*shown_range(counts, top_cosines))
    axis.set_yscale("symlog", linthresh=1)
    axis.set_xlabel("cosine to each dataset window")
    axis.set_ylabel("windows")
    axis.set_title(f"{label}: red lines, its top {len(top_cosines)}", fontsize=9)
    figure.tight_layout()
    _save(figure, path)


def shown_range(counts: np.ndarray, marks: np.ndarray, margin: float = 0.05) -> tuple:
    """The cosines a histogram shows: from its first occupied bin to its last, the marks
    included, widened by ``margin`` on each side and kept inside [-1, 1]."""
    occupied = np.flatnonzero(counts)
    low = min(HISTOGRAM_BINS[occupied[0]], *marks) if occupied.size else min(marks)
    high = max(HISTOGRAM_BINS[occupied[-1] + 1], *marks) if occupied.size else max(marks)
    return max(-1.0, low - margin), min(1.0, high + margin)


def label_offsets(points: np.ndarray, near: float) -> list[tuple[float, float]]:
    """Text offsets (points) for labels of ``points``: a label whose point is within
    ``near`` of earlier ones is stacked above theirs, so goals that collapse stay readable."""
    offsets = []
    for number, point in enumerate(points):
        close = np.linalg.norm(points[:number] - point, axis=1) <= near if number else []
        offsets.append((4.0, 4.0 + 9.0 * int(np.sum(close))))
    return offsets


def write_heat_map(path, cosines: np.ndarray, labels: list[str]) -> None:
    """The goals' cosine matrix, every cell labelled, goals in the order given."""
    count = len(labels)
    size = min(2.5 + 0.5 * count, 16)
    figure, axis = plt.subplots(figsize=(size + 1.5, size))
    image = axis.imshow(cosines, vmin=-1, vmax=1, cmap="RdBu_r")
    axis.set_xticks(range(count), labels, rotation=60, ha="right", fontsize=8)
    axis.set_yticks(range(count), labels, fontsize=8)
    if count <= 24:
        for i in range(count):
            for j in range(count):
                colour = "white" if abs(cosines[i, j]) > 0.6 else "black"
                axis.text(
                    j, i, f"{cosines[i, j]:.2f}", ha="center", va="center", fontsize=7, color=colour
                )
    figure.colorbar(image, ax=axis, label="cosine")
    axis.set_title("cosines between the goals")
    figure.tight_layout()
    _save(figure, path)


def write_map(
    path,
    points: np.ndarray,
    goal_points: np.ndarray,
    labels: list[str],
    tasks: list[str],
    explained: np.ndarray,
) -> None:
    """The windows as grey points, each goal as a marker coloured by task, labelled."""
    figure, axis = plt.subplots(figsize=(7, 5.5))
    axis.scatter(points[:, 0], points[:, 1], s=4, color="0.6", alpha=0.5, label="dataset windows")
    for number, task in enumerate(sorted(set(tasks))):
        chosen = [i for i, name in enumerate(tasks) if name == task]
        axis.scatter(
            goal_points[chosen, 0],
            goal_points[chosen, 1],
            s=60,
            marker="*",
            color=f"C{number % 10}",
            edgecolor="black",
            linewidth=0.5,
            label=task,
        )
    every = np.concatenate([points, goal_points])
    near = 0.02 * float(np.ptp(every, axis=0).max() or 1.0)
    offsets = label_offsets(goal_points, near)
    for (x, y), label, offset in zip(goal_points, labels, offsets, strict=True):
        axis.annotate(label, (x, y), textcoords="offset points", xytext=offset, fontsize=7)
    axis.set_xlabel(f"PC 1 ({100 * explained[0]:.1f} % of the windows' variance)")
    axis.set_ylabel(f"PC 2 ({100 * explained[1]:.1f} %)")
    axis.set_title("goals among the dataset's windows (PCA of unit video rows)")
    axis.legend(fontsize=7, loc="best")
    figure.tight_layout()
    _save(figure, path)
