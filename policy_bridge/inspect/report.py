"""``steve-audio inspect``: what each goal asks the policy to reach, shown by the dataset
windows nearest to it, before any rollout.

The report is one folder: ``index.html`` (its pictures beside it) and ``summary.json``. It
is written in a temporary folder beside its place and moved there whole, so a report is
never half-written, and an earlier report at that place is replaced only once the new one is
complete.
"""

import contextlib
import shutil
import sys
from pathlib import Path

import numpy as np

from jaxclip import __version__
from jaxclip.errors import UserInputError, option
from jaxclip.fileio import (
    atomic_dir,
    atomic_path,
    check_out_dir,
    read_json,
    write_json_atomic,
    write_text_atomic,
)
from jaxclip.progress import progress
from policy_bridge.inspect import figures
from policy_bridge.inspect.clips import CLIP_SUFFIX, write_clip
from policy_bridge.inspect.neighbours import (
    HISTOGRAM_BINS,
    ROW_CHUNK,
    NonFiniteRowError,
    distinct_moments,
    goal_cosines,
    nearest_rows,
    row_map,
)
from policy_bridge.inspect.page import render_pages
from policy_bridge.inspect.reach import (
    COLLAPSE_COSINE,
    OWN_TASK_SHARE,
    TOP_SHARE,
    collapsed_groups,
    goal_reach,
    task_reach,
    top_share_count,
)
from policy_bridge.inspect.rows import WindowRows
from policy_bridge.inspect.strips import STRIP_FRAMES, each_strip

REPORT_KIND = "inspect"  # summary.json's "report": what marks a folder as a report to replace.
DEFAULT_TOP_K = 8
# Below this cosine even the nearest window is far from a goal (60 degrees apart).
FAR_COSINE = 0.5
ZERO_ROWS_LISTED = 20  # Zero-length rows named in summary.json; all are counted.
POOL_MOMENTS = 16  # Ranked rows read per wanted moment: a moment spans 7 windows at 75 %.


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
        raise UserInputError(
            f"{option('top_k')} {k} is more than the {len(rows)} rows of {data_path}"
        )
    zero = np.flatnonzero(~goals["goal"].any(axis=1))
    if zero.size:
        raise UserInputError(
            f"{goals_path}: goal {int(zero[0])} is all zeros: it has no direction, so it is "
            "equally near every window"
        )


def build_summary(goals: dict, rows: WindowRows, k: int, sources: dict, raw: bool = False):
    """(everything the report shows, as JSON: per goal its neighbours, with where each row
    comes from, its reach over the rows' tasks and its cosine histogram; the goals' cosines,
    the collapsed groups and the tasks' reach; the map's figures) and the map itself, whose
    points the picture draws. ``raw``: the page shows the plain ranking, not one window a
    moment."""
    labels = goal_labels(goals)
    found, moments = _neighbourhoods(goals["goal"], rows, k, data=sources.get("data"))
    cosines = goal_cosines(goals["goal"])
    mapped = row_map(rows.video)
    summary = {
        "tool": "steve-audio",
        "version": __version__,
        "report": REPORT_KIND,
        **sources,
        "rows": len(rows),
        "dim": rows.dim,
        "top_k": k,
        "shown": "ranking" if raw else "moments",
        "top_share": TOP_SHARE,
        "top_share_rows": top_share_count(len(rows)),
        "collapse_cosine": COLLAPSE_COSINE,
        "own_task_share": OWN_TASK_SHARE,
        "zero_rows": found.zero_rows[:ZERO_ROWS_LISTED].tolist(),
        "zero_row_count": int(found.zero_rows.size),
        "rows_have_tasks": rows.task is not None,
        "histogram_edges": HISTOGRAM_BINS.tolist(),
        "goals": [],
        "goal_cosines": np.round(cosines, 6).tolist(),
        "collapsed": [],
        "task_reach": None,
        "map": {
            "explained_variance": mapped.explained.tolist(),
            "rows_drawn": len(mapped.sample),
            "goals": np.round(mapped.place(goals["goal"]), 6).tolist(),
        },
        "warnings": [],
    }
    for number, label in enumerate(labels):
        ranking = [_neighbour(rows, row, cos) for row, cos in _ranked(found, number, k)]
        distinct = [_neighbour(rows, row, found_cosine) for row, found_cosine in moments[number]]
        summary["goals"].append(
            {
                "label": label,
                "file": goals["file"][number],
                "task": goals["task"][number],
                "modality": goals["modality"][number],
                "neighbours": ranking if raw else distinct,
                "neighbours_raw": ranking,
                "neighbours_moments": distinct,
                "histogram": found.histogram[number].tolist(),
            }
        )
    if rows.task is not None:
        _add_reach(summary, found, rows)
    summary["collapsed"] = [
        {
            "goals": group,
            "labels": [labels[i] for i in group],
            "tasks": sorted({goals["task"][i] for i in group}),
            "min_cosine": round(float(min(cosines[i, j] for i in group for j in group)), 6),
        }
        for group in collapsed_groups(cosines)
    ]
    nearest = max(goal["neighbours"][0]["cosine"] for goal in summary["goals"])
    if nearest < FAR_COSINE:
        summary["warnings"].append(
            f"every goal's nearest window is at a cosine below {FAR_COSINE} (the highest is "
            f"{nearest:.3f}): the goals are far from every window, so their neighbours say "
            "little of what they ask for"
        )
    if rows.unfinished:
        summary["warnings"].append(
            f"{sources.get('data')}: its build has not finished ({rows.unfinished} videos "
            "pending): the report covers the rows written so far"
        )
    return summary, mapped


def _neighbourhoods(goal: np.ndarray, rows: WindowRows, k: int, data):
    """(the ranked neighbours of every goal, deep enough for its top 1 % and its ``k``
    distinct moments, and those moments as (row, cosine) lists). The ranking is read again,
    deeper, while a goal has fewer than ``k`` moments and rows are left."""
    depth = min(len(rows), max(top_share_count(len(rows)), POOL_MOMENTS * k))
    while True:
        bar = progress(total=len(rows), desc="inspect: cosines", unit="row", file=sys.stderr)
        with bar:
            try:
                found = nearest_rows(goal, rows.video, depth, ROW_CHUNK, bar.update)
            except NonFiniteRowError as error:
                raise UserInputError(f"{data}: video {error}") from None
        moments = []
        for number in range(len(goal)):
            kept = distinct_moments(found.rows[number], rows.episode, rows.start_s, k)
            cosine_of = dict(
                zip(found.rows[number].tolist(), found.cosines[number].tolist(), strict=True)
            )
            moments.append([(int(row), cosine_of[int(row)]) for row in kept])
        if depth == len(rows) or all(len(m) == k for m in moments):
            return found, moments
        depth = min(len(rows), depth * 4)


def _ranked(found, number: int, k: int):
    return zip(found.rows[number][:k].tolist(), found.cosines[number][:k].tolist(), strict=True)


def _neighbour(rows: WindowRows, row: int, cosine: float) -> dict:
    episode, start = rows.place(row)
    return {
        "row": int(row),
        "cosine": round(float(cosine), 6),
        "episode": episode,
        "start_s": None if start is None else round(start, 6),
        "task": None if rows.task is None else rows.task[row],
    }


def _add_reach(summary: dict, found, rows: WindowRows) -> None:
    """Each goal's ``reach`` over the tasks of its shown neighbours and of its top 1 % of
    rows, and the reach of each task of the goals."""
    row_tasks = set(rows.task)
    wide = summary["top_share_rows"]
    reaches = []
    for number, goal in enumerate(summary["goals"]):
        near = [n["task"] for n in goal["neighbours"]]
        widest = [rows.task[row] for row in found.rows[number][:wide].tolist()]
        reach = goal_reach(goal["task"], near, widest, row_tasks)
        goal["reach"] = reach.record()
        reaches.append(reach)
    counts = [len(goal["neighbours"]) for goal in summary["goals"]]
    summary["task_reach"] = [entry.record() for entry in task_reach(reaches, counts)]


def write_report(
    goals: dict,
    rows: WindowRows,
    out,
    k: int = DEFAULT_TOP_K,
    sources: dict | None = None,
    strip_frames: int = STRIP_FRAMES,
    raw: bool = False,
    clips: bool = True,
) -> dict:
    """Writes the report of ``goals`` against ``rows`` to ``out``; returns its summary,
    whose ``warnings`` say what the report could not show."""
    out = check_out_dir(
        out, f"it holds no earlier inspect report: give a new {option('out')}", may_hold=_is_report
    )
    summary, mapped = build_summary(goals, rows, k, sources or {}, raw)
    with atomic_dir(out, replace=True) as work:  # An earlier report is replaced whole.
        _write_media(work, summary, rows, mapped, strip_frames, clips)
        write_json_atomic(work / "summary.json", summary)
        for name, text in render_pages(summary).items():
            (work / name).parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(work / name, text)
    return summary


def _is_report(out: Path) -> bool:
    """Whether ``out`` holds an earlier inspect report, which a new one may replace."""
    marker = out / "summary.json"
    earlier = None
    if marker.is_file():
        with contextlib.suppress(UserInputError):
            earlier = read_json(marker)
    return isinstance(earlier, dict) and earlier.get("report") == REPORT_KIND


def _write_media(work: Path, summary: dict, rows: WindowRows, mapped, strip_frames, clips):
    goals = summary["goals"]
    figures.write_map(
        work / "map.png",
        mapped.points,
        np.array(summary["map"]["goals"]),
        [goal["task"] for goal in goals],
        None if rows.task is None else [rows.task[i] for i in mapped.sample.tolist()],
        mapped.explained,
    )
    _copy_prompts(work, summary)
    _write_strips(work, summary, rows, strip_frames, clips)


def _copy_prompts(work: Path, summary: dict) -> None:
    """Each ``.wav`` prompt's own file beside the page, for its player."""
    for number, goal in enumerate(summary["goals"]):
        goal["prompt_audio"] = None
        source = Path(goal["file"]) if goal["file"] else None
        if source is None or source.suffix.lower() != ".wav" or not source.is_file():
            continue
        goal["prompt_audio"] = f"prompts/goal{number}.wav"
        (work / "prompts").mkdir(exist_ok=True)
        with atomic_path(work / goal["prompt_audio"], suffix=".wav") as tmp:
            shutil.copyfile(source, tmp)


def _write_strips(work: Path, summary: dict, rows: WindowRows, strip_frames: int, clips) -> None:
    """Each shown neighbour's strip and clip (one per row, shared by the goals that show
    it), or why it has none (``strip_problem``), and each neighbour's video path."""
    goals = summary["goals"]
    shown = [n for goal in goals for n in goal["neighbours"]]
    every = [n for goal in goals for key in NEIGHBOUR_LISTS for n in goal[key]]
    found = {}
    if rows.has_frames:
        found = rows.find_videos({n["episode"] for n in shown})
    root = rows.root
    for neighbour in every:
        video = found.get(neighbour["episode"])
        neighbour["video"] = None if video is None or video.path is None else str(video.path)
        neighbour["video_shown"] = _relative(video.path, root) if video and video.path else None
        neighbour["video_verified"] = None if video is None else video.verified
    for episode, video in sorted(found.items()):
        if video.problem:
            summary["warnings"].append(f"episode {episode}: {video.problem}")
    windows, places = {}, []
    for neighbour in shown:
        neighbour.update(strip=None, clip=None, strip_ticks=None)
        video = found.get(neighbour["episode"])
        if not rows.has_frames or neighbour["start_s"] is None:
            neighbour["strip_problem"] = "no frames: the rows name no source video"
            continue
        if video.problem:
            neighbour["strip_problem"] = video.problem
            continue
        windows.setdefault(neighbour["row"], (video.path, neighbour["start_s"]))
        places.append(neighbour)
    order = list(windows)
    videos = len({path for path, _ in windows.values()})
    bar = progress(
        total=videos, desc="inspect: frames", unit="video", file=sys.stderr, disable=not videos
    )
    made = {}
    with bar:
        for number, strip in each_strip(
            [windows[row] for row in order],
            rows.sampling,
            rows.resize,
            strip_frames,
            clips=clips,
            audio_stream=rows.audio_stream,
            on_video=lambda: bar.update(1),
        ):
            made[order[number]] = _write_window(work, order[number], strip, clips)
    for neighbour in places:
        neighbour.update(made[neighbour["row"]])
    if shown and places and not any(n["strip"] for n in shown):
        summary["warnings"].append("no strip could be read: none of the videos is readable")


NEIGHBOUR_LISTS = ("neighbours_raw", "neighbours_moments")


def _write_window(work: Path, row: int, strip, clips: bool) -> dict:
    """The files of one window: its strip and, with ``clips``, its clip; their names."""
    written = {"strip_ticks": strip.ticks.tolist(), "strip_problem": strip.problem}
    if strip.problem:
        return written
    written["strip"] = f"strips/row{row}.jpg"
    figures.write_strip(work / written["strip"], strip.frames)
    if clips:
        written["clip"] = f"clips/row{row}{CLIP_SUFFIX}"
        written["clip_audio_problem"] = strip.audio_problem
        (work / "clips").mkdir(exist_ok=True)
        write_clip(work / written["clip"], strip.clip_frames, strip.audio)
    return written


def _relative(path: Path, root: Path | None) -> str:
    """``path`` from ``root`` where it is under it, else whole."""
    if root is not None:
        try:
            return str(Path(path).relative_to(root))
        except ValueError:
            pass
    return str(path)
