"""The report's pictures, each written atomically: a window's strip of frames and the 2-D map
of the windows and goals."""

import matplotlib
import numpy as np

matplotlib.use("Agg")  # Reports are written where no display is.
import matplotlib.pyplot as plt  # noqa: E402

from jaxclip.fileio import atomic_path  # noqa: E402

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


def task_style(number: int) -> dict:
    """The colour and marker of the ``number``-th task: 20 colours, then the same colours
    with other markers, so no two of 80 tasks look alike."""
    colours = plt.get_cmap("tab20").colors
    markers = ("*", "D", "^", "s")
    return {"color": colours[number % 20], "marker": markers[(number // 20) % len(markers)]}


def label_groups(points: np.ndarray, near: float) -> list[list[int]]:
    """The goals drawn as one label each: points within ``near`` of a group's first point
    join it (in order), so goals that collapse get one label, not a pile."""
    groups: list[list[int]] = []
    for number, point in enumerate(points):
        for group in groups:
            if np.linalg.norm(points[group[0]] - point) <= near:
                group.append(number)
                break
        else:
            groups.append([number])
    return groups


def group_label(numbers: list[int], shown: int = 6) -> str:
    """``0, 3, 5`` or, past ``shown`` goals, the first ones and how many more."""
    head = ", ".join(map(str, numbers[:shown]))
    return head if len(numbers) <= shown else f"{head} … (+{len(numbers) - shown})"


def write_map(
    path,
    points: np.ndarray,
    goal_points: np.ndarray,
    goal_tasks: list[str],
    row_tasks: list[str] | None,
    explained: np.ndarray,
) -> None:
    """The windows as small points (coloured by their task where the rows have one, grey
    otherwise), each goal a large marker in its task's colour, labelled with its number;
    one legend of the tasks, beside the plot."""
    tasks = sorted(set(goal_tasks) | set(row_tasks or []))
    style = {task: task_style(n) for n, task in enumerate(tasks)}
    figure, axis = plt.subplots(figsize=(9.5, 6.0))
    if row_tasks is None:
        axis.scatter(points[:, 0], points[:, 1], s=4, color="0.6", alpha=0.5, linewidth=0)
    else:
        chosen = np.array(row_tasks)
        for task in sorted(set(row_tasks)):
            mine = chosen == task
            axis.scatter(
                points[mine, 0], points[mine, 1], s=4, color=style[task]["color"], alpha=0.35,
                linewidth=0,
            )  # fmt: skip
    for task in sorted(set(goal_tasks)):
        mine = [i for i, name in enumerate(goal_tasks) if name == task]
        axis.scatter(
            goal_points[mine, 0], goal_points[mine, 1], s=90, edgecolor="black",
            linewidth=0.6, **style[task],
        )  # fmt: skip
    every = np.concatenate([points, goal_points])
    near = 0.02 * float(np.ptp(every, axis=0).max() or 1.0)
    for group in label_groups(goal_points, near):
        x, y = goal_points[group[0]]
        axis.annotate(
            group_label(group), (x, y), textcoords="offset points", xytext=(5, 5), fontsize=7,
            bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "0.7", "alpha": 0.8},
        )  # fmt: skip
    handles = [
        plt.Line2D([], [], linestyle="", markeredgecolor="black", markersize=7, **style[task])
        for task in tasks
    ]
    axis.legend(handles, tasks, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                ncol=1 + len(tasks) // 30, title="task", title_fontsize=8)  # fmt: skip
    axis.margins(0.08)
    axis.set_xlabel(f"PC 1 ({100 * explained[0]:.1f} % of the windows' variance)")
    axis.set_ylabel(f"PC 2 ({100 * explained[1]:.1f} %)")
    axis.set_title("goals among the dataset's windows (PCA of unit video rows)", pad=10)
    figure.tight_layout()
    _save(figure, path)
