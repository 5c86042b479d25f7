"""``steve-audio inspect``: what each goal asks the policy to reach, shown by the dataset
windows nearest to it, before any rollout.

The report is one folder: ``index.html`` (its pictures beside it) and ``summary.json``. It
is written in a temporary folder beside its place and moved there whole, so a report is
never half-written, and an earlier report at that place is replaced only once the new one is
complete.
"""

import contextlib
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from jaxclip import __version__
from jaxclip.errors import UserInputError
from jaxclip.fileio import current_umask, read_json, write_json_atomic, write_text_atomic
from jaxclip.progress import progress
from policy_bridge.inspect import figures
from policy_bridge.inspect.neighbours import (
    HISTOGRAM_BINS,
    ROW_CHUNK,
    goal_cosines,
    nearest_rows,
    row_map,
    task_confusion,
)
from policy_bridge.inspect.page import render_page
from policy_bridge.inspect.rows import WindowRows
from policy_bridge.inspect.strips import STRIP_FRAMES, read_strips

REPORT_KIND = "inspect"  # summary.json's "report": what marks a folder as a report to replace.
DEFAULT_TOP_K = 8


def goal_labels(goals: dict) -> list[str]:
    """A short unique name per goal: ``task/file stem`` (or ``goal N`` without a file)."""
    labels = []
    for number, (task, file) in enumerate(zip(goals["task"], goals["file"], strict=True)):
        label = f"{task}/{Path(file).stem}" if file else f"goal {number}"
        labels.append(label)
    counts = {label: labels.count(label) for label in labels}
    return [f"{label} #{n}" if counts[label] > 1 else label for n, label in enumerate(labels)]


def check_inputs(goals: dict, rows: WindowRows, k: int, goals_path, data_path) -> None:
    dim = goals["goal"].shape[1]
    if rows.dim != dim:
        raise UserInputError(
            f"{data_path}: its video rows are {rows.dim}-d, the goals of {goals_path} {dim}-d; "
            "goals live in MineCLIP's 512-d visual space"
        )
    if k > len(rows):
        raise UserInputError(f"--top-k {k} is more than the {len(rows)} rows of {data_path}")


def build_summary(goals: dict, rows: WindowRows, k: int, sources: dict):
    """(everything the report shows, as JSON: per goal its neighbours, with where each row
    comes from, and its cosine histogram; the goals' cosines; the task confusion; the map's
    figures) and the map itself, whose points the picture draws."""
    labels = goal_labels(goals)
    bar = progress(total=len(rows), desc="inspect: cosines", unit="row", file=sys.stderr)
    with bar:
        found = nearest_rows(goals["goal"], rows.video, k, ROW_CHUNK, bar.update)
    cosines = goal_cosines(goals["goal"])
    tasks = list(goals["task"])
    confusion = None
    if len(set(tasks)) > 1:
        confusion = [entry.record() for entry in task_confusion(cosines, tasks)]
    mapped = row_map(rows.video)
    summary = {
        "tool": "steve-audio",
        "version": __version__,
        "report": REPORT_KIND,
        **sources,
        "rows": len(rows),
        "dim": rows.dim,
        "top_k": k,
        "histogram_edges": HISTOGRAM_BINS.tolist(),
        "goals": [],
        "goal_cosines": np.round(cosines, 6).tolist(),
        "task_confusion": confusion,
        "map": {
            "explained_variance": mapped.explained.tolist(),
            "rows_drawn": len(mapped.sample),
            "goals": np.round(mapped.place(goals["goal"]), 6).tolist(),
        },
    }
    for number, label in enumerate(labels):
        neighbours = []
        for row, cosine in zip(found.rows[number], found.cosines[number], strict=True):
            video, start = rows.source(int(row))
            neighbours.append(
                {
                    "row": int(row),
                    "cosine": round(float(cosine), 6),
                    "episode": None if rows.episode is None else int(rows.episode[row]),
                    "start_s": None if start is None else round(start, 6),
                    "video": None if video is None else str(video),
                    "task": None if rows.task is None else rows.task[row],
                }
            )
        summary["goals"].append(
            {
                "label": label,
                "file": goals["file"][number],
                "task": goals["task"][number],
                "modality": goals["modality"][number],
                "neighbours": neighbours,
                "histogram": found.histogram[number].tolist(),
            }
        )
    return summary, mapped


def write_report(
    goals: dict,
    rows: WindowRows,
    out,
    k: int = DEFAULT_TOP_K,
    sources: dict | None = None,
    strip_frames: int = STRIP_FRAMES,
) -> dict:
    """Writes the report of ``goals`` against ``rows`` to ``out``; returns its summary."""
    out = Path(out)
    _check_out(out)
    summary, mapped = build_summary(goals, rows, k, sources or {})
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        _write_pictures(work, summary, rows, mapped, strip_frames)
        write_json_atomic(work / "summary.json", summary)
        write_text_atomic(work / "index.html", render_page(summary))
        os.chmod(work, 0o777 & ~current_umask())  # mkdtemp's 0700 would surprise readers.
        _replace(work, out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return summary


def _check_out(out: Path) -> None:
    """``out`` may be new, empty, or an earlier report, which the new one replaces."""
    if not out.exists():
        return
    if not out.is_dir():
        raise UserInputError(f"{out}: exists and is not a directory; give a new --out")
    if not any(out.iterdir()):
        return
    marker = out / "summary.json"
    earlier = None
    if marker.is_file():
        with contextlib.suppress(UserInputError):
            earlier = read_json(marker)
    if not (isinstance(earlier, dict) and earlier.get("report") == REPORT_KIND):
        raise UserInputError(
            f"{out}: is not empty and holds no earlier inspect report; give a new --out"
        )


def _replace(work: Path, out: Path) -> None:
    if not out.exists():
        os.rename(work, out)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
    os.rename(out, old / out.name)
    os.rename(work, out)
    shutil.rmtree(old, ignore_errors=True)


def _write_pictures(work: Path, summary: dict, rows: WindowRows, mapped, strip_frames) -> None:
    goals = summary["goals"]
    labels = [goal["label"] for goal in goals]
    figures.write_heat_map(work / "goal_cosines.png", np.array(summary["goal_cosines"]), labels)
    goal_points = np.array(summary["map"]["goals"])
    figures.write_map(
        work / "map.png",
        mapped.points,
        goal_points,
        labels,
        [goal["task"] for goal in goals],
        mapped.explained,
    )
    for number, goal in enumerate(goals):
        goal["histogram_image"] = f"histograms/goal{number}.png"
        top = np.array([n["cosine"] for n in goal["neighbours"]])
        figures.write_histogram(
            work / goal["histogram_image"], np.array(goal["histogram"]), top, goal["label"]
        )
    _write_strips(work, goals, rows, strip_frames)


def _write_strips(work: Path, goals: list[dict], rows: WindowRows, strip_frames: int) -> None:
    """Each neighbour's strip, or why it has none (``strip_problem``)."""
    windows, places = [], []
    for number, goal in enumerate(goals):
        for rank, neighbour in enumerate(goal["neighbours"]):
            neighbour["strip"] = None
            if rows.videos is None or neighbour["start_s"] is None:
                neighbour["strip_problem"] = "no frames: the rows name no source video"
                continue
            if neighbour["video"] is None:
                neighbour["strip_problem"] = f"episode {neighbour['episode']} names no video"
                continue
            windows.append((Path(neighbour["video"]), neighbour["start_s"]))
            places.append((number, rank))
    videos = len({path for path, _ in windows})
    bar = progress(
        total=videos, desc="inspect: frames", unit="video", file=sys.stderr, disable=not videos
    )
    with bar:
        strips = read_strips(
            windows, rows.sampling, rows.resize, strip_frames, lambda: bar.update(1)
        )
    for (number, rank), strip in zip(places, strips, strict=True):
        neighbour = goals[number]["neighbours"][rank]
        neighbour["strip_ticks"] = strip.ticks.tolist()
        if strip.problem:
            neighbour["strip_problem"] = strip.problem
            continue
        neighbour["strip"] = f"strips/goal{number}_{rank}.jpg"
        neighbour["strip_problem"] = None
        figures.write_strip(work / neighbour["strip"], strip.frames)
