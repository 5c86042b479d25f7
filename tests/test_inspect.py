"""``steve-audio inspect`` through the CLI: the reported neighbours of hand-built embeddings,
strips and clips of frame-index videos checked frame by frame, what planted goals reach, the
HTML parsed, refusals, replacing a report. The numbers alone are in
tests/test_inspect_numbers.py, the videos' matching in tests/test_inspect_videos.py, what a
browser shows in tests/test_inspect_browser.py."""

import json
import math
import os
import shutil
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from experiments.synthetic_video import decode_index, write_video
from jaxclip.data.dataset_dir import shard_path
from jaxclip.fileio import file_digest, save_npz_atomic
from policy_bridge.inspect.figures import STRIP_GAP
from policy_bridge.media.windows import frame_offsets
from tests.test_inspect_numbers import DIM, at_angle, basis, planted_goals


def write_goals(path, goals, tasks=None, files=None):
    arrays = {"goal": np.asarray(goals, np.float32)}
    if tasks is not None:
        arrays["task"] = np.array(tasks)
    if files is not None:
        arrays["file"] = np.array(files)
    save_npz_atomic(path, arrays)  # np.savez cannot take an array named "file".
    return path


def report(cli, goals, data, out, *options):
    """``steve-audio inspect`` of ``goals`` against ``data`` into ``out``."""
    return cli("inspect", "--goals", goals, "--data", data, "--out", out, *options)


def summary_of(report: Path) -> dict:
    return json.loads((report / "summary.json").read_text())


# Rows at known angles in the first plane, of different lengths (cosine ignores length).
ROW_ANGLES = [90.0, 10.0, 0.0, 45.0, 180.0, 10.0, 100.0, 20.0]
ROW_LENGTHS = [1.0, 2.0, 0.5, 3.0, 1.0, 1.0, 4.0, 1.5]


def angle_rows() -> np.ndarray:
    return np.stack([n * at_angle(a) for a, n in zip(ROW_ANGLES, ROW_LENGTHS, strict=True)])


def test_neighbours_are_the_rows_nearest_by_construction(cli, tmp_path):
    np.savez(tmp_path / "rows.npz", video=angle_rows())
    goals = write_goals(tmp_path / "goals.npz", [at_angle(0.0), 3 * at_angle(95.0)])
    result = report(cli, goals, tmp_path / "rows.npz", tmp_path / "report", "--top-k", "4")
    assert result.code == 0, result.err
    first, second = summary_of(tmp_path / "report")["goals"]
    # Goal at 0 deg: rows at 0, 10 (rows 1 and 5: the lower first), 20 degrees.
    assert [n["row"] for n in first["neighbours"]] == [2, 1, 5, 7]
    expected = [
        1.0,
        math.cos(math.radians(10)),
        math.cos(math.radians(10)),
        math.cos(math.radians(20)),
    ]
    np.testing.assert_allclose([n["cosine"] for n in first["neighbours"]], expected, atol=1e-6)
    # Goal at 95 deg: rows at 90 and 100 (5 deg each: the lower row first), 45, then 20.
    assert [n["row"] for n in second["neighbours"]] == [0, 6, 3, 7]
    np.testing.assert_allclose(
        [n["cosine"] for n in second["neighbours"]],
        [math.cos(math.radians(d)) for d in (5, 5, 50, 75)],
        atol=1e-6,
    )
    # Rows without episode or time: no frames, and the page says so.
    assert first["neighbours"][0]["strip"] is None
    assert first["neighbours"][0]["strip_problem"] == "no frames: the rows name no source video"


ROW_TASKS = ["B", "A", "A", "A", "C", "B", "B", "A"]


def test_the_report_shows_what_tasks_each_goal_reaches(cli, tmp_path):
    goals, tasks = planted_goals()
    files = [f"/prompts/{t}/{n}.wav" for n, t in enumerate(tasks)]
    path = write_goals(tmp_path / "goals.npz", goals, tasks, files)
    np.savez(tmp_path / "rows.npz", video=angle_rows(), task=np.array(ROW_TASKS))
    result = report(cli, path, tmp_path / "rows.npz", tmp_path / "r", "--top-k", "3")
    assert result.code == 0, result.err
    summary = summary_of(tmp_path / "r")
    # By hand, from the angles: A0 -> rows 2, 1, 5 (0, 10, 10 deg); A30 -> 7, 3, 1; A40 ->
    # 3, 7, 1; B5 -> 1, 2, 5 (5 deg each: rounding orders them); B90 -> 0, 6, 3; C180 ->
    # 4, 6, 0.
    neighbours = [[n["row"] for n in goal["neighbours"]] for goal in summary["goals"]]
    neighbours[3].sort()
    assert neighbours == [[2, 1, 5], [7, 3, 1], [3, 7, 1], [1, 2, 5], [0, 6, 3], [4, 6, 0]]
    reach = [goal["reach"] for goal in summary["goals"]]
    assert [r["top_task"] for r in reach] == ["A", "A", "A", "A", "B", "B"]
    assert [r["own_task_share"] for r in reach] == [0.666667, 1.0, 1.0, 0.333333, 0.666667,
                                                    0.333333]  # fmt: skip
    assert [r["flagged"] for r in reach] == [False, False, False, True, False, True]
    assert [r["margin"] for r in reach] == [0.333333, 1.0, 1.0, 0.333333, 0.333333, 0.333333]
    # The top 1 % of 8 rows is one row: each goal's nearest.
    assert [r["top_share_shares"] for r in reach] == [{"A": 1.0}] * 4 + [{"B": 1.0}, {"C": 1.0}]
    assert summary["task_reach"] == [
        {"task": "A", "goals": 3, "own_share": round(8 / 9, 6), "flagged": 0},
        {"task": "B", "goals": 2, "own_share": 0.5, "flagged": 1},
        {"task": "C", "goals": 1, "own_share": round(1 / 3, 6), "flagged": 1},
    ]
    # The table agrees with a count from the neighbour rows the summary lists.
    for goal in summary["goals"]:
        own = sum(n["task"] == goal["task"] for n in goal["neighbours"])
        assert goal["reach"]["own_task_share"] == round(own / len(goal["neighbours"]), 6)
    # A0 and B5 are 5 degrees apart (cosine 0.9962): one goal in all but name.
    (group,) = summary["collapsed"]
    assert (group["goals"], group["labels"], group["tasks"]) == ([0, 3], ["A/0", "B/3"], ["A", "B"])
    assert group["min_cosine"] == pytest.approx(math.cos(math.radians(5)), abs=1e-6)
    assert "2 goals collapse into one" in result.err and "A/0, B/3" in result.err
    assert [g["label"] for g in summary["goals"]] == ["A/0", "A/1", "A/2", "B/3", "B/4", "C/5"]
    np.testing.assert_allclose(summary["goal_cosines"][0][3], math.cos(math.radians(5)), atol=1e-6)
    page = PageParts.of(tmp_path / "r" / "index.html")
    for label in ["A/0", "B/4", "C/5"]:
        assert label in page.text
    assert "89 %" in page.text and "50 %" in page.text and "33 %" in page.text
    assert page.text.count("mostly another task") == 2
    assert "Goals that collapse into one" in page.text
    for number in range(6):
        assert f"goals/goal{number}.html" in page.links
        assert (tmp_path / "r" / "goals" / f"goal{number}.html").is_file()
    assert (tmp_path / "r" / "map.png").is_file() and page.images == ["map.png"]
    by_margin = PageParts.of(tmp_path / "r" / "by_margin.html")
    first = [link for link in by_margin.links if link.startswith("goals/")][-6:]  # The table.
    # Least certain first: margins 1/3 (goals 0, 3, 4, 5, by number), then 1.0 (1, 2).
    assert first == [f"goals/goal{n}.html" for n in (0, 3, 4, 5, 1, 2)]


class PageParts(HTMLParser):
    """The text and the image sources of a page, by the standard library's parser."""

    def __init__(self):
        super().__init__()
        self.images, self.chunks, self.tags, self.links, self.media = [], [], set(), [], []

    def handle_starttag(self, tag, attributes):
        self.tags.add(tag)
        attributes = dict(attributes)
        if tag == "img":
            self.images.append(attributes["src"])
        if tag == "a":
            self.links.append(attributes["href"])
        if tag in ("audio", "video"):
            self.media.append(attributes["src"])

    def handle_data(self, data):
        self.chunks.append(data)

    @property
    def text(self) -> str:
        return " ".join(self.chunks)

    @classmethod
    def of(cls, path: Path) -> "PageParts":
        parser = cls()
        parser.feed(path.read_text())
        parser.close()
        return parser


FPS = 30
LATE_FRAMES = 0.5 + np.arange(105) / FPS  # Frames from 0.5 s to 4 s; audio from 0.


def expected_frame(tick: int, frame_times=None) -> int:
    """By hand: tick g is g / 32 s after the container's start; it shows the latest frame at
    or before it."""
    moment = tick / 32 + 1e-6
    if frame_times is None:
        return math.floor(moment * FPS)
    return int(np.searchsorted(frame_times, moment, side="right") - 1)


def strip_indices(path: Path, count: int) -> list[int]:
    image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    width = (image.shape[1] - (count - 1) * STRIP_GAP) // count
    return [
        decode_index(image[:, i * (width + STRIP_GAP) : i * (width + STRIP_GAP) + width])
        for i in range(count)
    ]


@pytest.fixture(scope="module")
def indexed_videos(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("indexed")
    write_video(root / "a_plain.mkv", 4.0, seed=1, audio_codec="pcm_s16le")
    write_video(root / "b_late.mkv", 4.0, seed=2, audio_codec="pcm_s16le", frame_times=LATE_FRAMES)
    return root


@pytest.fixture(scope="module")
def other_video(tmp_path_factory) -> Path:
    """A third video, kept apart from the root so that its search still finds two."""
    path = tmp_path_factory.mktemp("other") / "c_other.mkv"
    write_video(path, 4.0, seed=3, audio_codec="pcm_s16le")
    return path


def write_ds(folder: Path, videos: list[Path], starts: list[list[float]], sampling="floor"):
    """A DS/ by hand: one shard per video with rows at ``starts``, its manifest recording
    each video's size and content hash (the builder's ``file_digest``); each row's video
    embedding is a basis vector, so goal i's nearest row is known."""
    sources, row = [], 0
    for episode, (video, times) in enumerate(zip(videos, starts, strict=True)):
        n = len(times)
        rows = np.zeros((n, DIM), np.float32)
        for i in range(n):
            rows[i, row + i] = 1.0
        row += n
        path = shard_path(folder, episode)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(
            path,
            audio=np.zeros((n, 527), np.float32),
            video=rows,
            episode=np.full(n, episode),
            start_s=np.array(times, np.float32),
            task=np.array([video.stem] * n),
        )
        sources.append(
            {
                "path": str(video),
                "episode": episode,
                "status": "done",
                "rows": n,
                "size": video.stat().st_size if video.is_file() else None,
                "hash": file_digest(video) if video.is_file() else f"h{episode}",
            }
        )
    manifest = {
        "settings": {"frame_sampling": sampling, "resize": "linear"},
        "encoders": {},
        "sources": sources,
    }
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


@pytest.mark.parametrize("sampling", ["floor", "stride"])
def test_each_strip_shows_its_windows_frames(cli, indexed_videos, tmp_path, sampling):
    videos = [indexed_videos / "a_plain.mkv", indexed_videos / "b_late.mkv"]
    starts = [[1.0, 1.25, 2.5], [0.5, 1.75, 3.0]]
    ds = write_ds(tmp_path / "ds", videos, starts, sampling)
    goals = write_goals(tmp_path / "goals.npz", [basis(*np.eye(6)[r]) for r in (4, 0, 5)])
    result = report(cli, goals, ds, tmp_path / "r", "--top-k", "1")
    assert result.code == 0, result.err
    last = {"floor": 31, "stride": 30}[sampling]
    for goal, (video, start, times) in zip(
        summary_of(tmp_path / "r")["goals"],
        [(videos[1], 1.75, LATE_FRAMES), (videos[0], 1.0, None), (videos[1], 3.0, LATE_FRAMES)],
        strict=True,
    ):
        (neighbour,) = goal["neighbours"]
        assert (neighbour["video"], neighbour["start_s"]) == (str(video), start)
        assert neighbour["episode"] == videos.index(video)
        ticks = [round(start * 32) + offset for offset in (0, 10, 20, last)]
        assert neighbour["strip_ticks"] == ticks
        shown = strip_indices(tmp_path / "r" / neighbour["strip"], 4)
        assert shown == [expected_frame(t, times) for t in ticks]
        assert neighbour["task"] == video.stem


def test_npz_rows_find_their_videos_under_videos_root(cli, indexed_videos, tmp_path):
    np.savez(
        tmp_path / "rows.npz",
        video=np.stack([basis(1), basis(0, 1)]),
        episode=np.array([1, 0]),
        start_s=np.array([2.0, 1.5]),
    )
    goals = write_goals(tmp_path / "goals.npz", [basis(1)])
    result = report(
        cli,
        goals,
        tmp_path / "rows.npz",
        tmp_path / "r",
        "--top-k",
        "1",
        "--videos-root",
        indexed_videos,
        "--strip-frames",
        "2",
    )
    assert result.code == 0, result.err
    (neighbour,) = summary_of(tmp_path / "r")["goals"][0]["neighbours"]
    assert neighbour["video"] == str(indexed_videos / "b_late.mkv")  # Episode 1, sorted.
    assert strip_indices(tmp_path / "r" / neighbour["strip"], 2) == [
        expected_frame(64, LATE_FRAMES),
        expected_frame(95, LATE_FRAMES),
    ]
    # Without --videos-root the same rows have no frames; with --no-frames neither.
    for extra in ([], ["--videos-root", indexed_videos, "--no-frames"]):
        result = report(
            cli, goals, tmp_path / "rows.npz", tmp_path / "plain", "--top-k", "1", *extra
        )
        assert result.code == 0, result.err
        (neighbour,) = summary_of(tmp_path / "plain")["goals"][0]["neighbours"]
        assert neighbour["strip"] is None and neighbour["video"] is None
        assert neighbour["strip_problem"] == "no frames: the rows name no source video"


def test_a_video_no_longer_there_is_said_and_the_rest_is_written(cli, indexed_videos, tmp_path):
    moved = tmp_path / "moved.mkv"
    shutil.copy(indexed_videos / "a_plain.mkv", moved)
    ds = write_ds(tmp_path / "ds", [moved, indexed_videos / "b_late.mkv"], [[1.0], [2.0]])
    moved.unlink()
    goals = write_goals(tmp_path / "goals.npz", [basis(1), basis(0, 1)])
    result = report(cli, goals, ds, tmp_path / "r", "--top-k", "1")
    assert result.code == 0, result.err
    first, second = summary_of(tmp_path / "r")["goals"]
    assert first["neighbours"][0]["strip"] is None
    assert first["neighbours"][0]["strip_problem"] == f"{moved} is no longer there"
    assert second["neighbours"][0]["strip"] == "strips/row1.jpg"
    assert f"warning: episode 0: {moved} is no longer there" in result.err
    assert "1 of 2 windows have no strip" in result.err and "give --videos-root" in result.err
    page = PageParts.of(tmp_path / "r" / "goals" / "goal0.html")
    assert f"{moved} is no longer there" in page.text and page.images == []
    assert PageParts.of(tmp_path / "r" / "goals" / "goal1.html").images == ["../strips/row1.jpg"]
    assert (
        f"episode 0: {moved} is no longer there" in PageParts.of(tmp_path / "r" / "index.html").text
    )


def write_video_copy(path: Path, source: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(source, path)
    return path


def test_moved_videos_are_found_by_content_never_by_name(
    cli, indexed_videos, other_video, tmp_path
):
    """Two task folders each hold a clip1.mkv; after a move into another layout, with a
    video that sorts first and a same-named decoy, every strip is still of its own video."""
    built = tmp_path / "built"
    plain = write_video_copy(built / "dig" / "clip1.mkv", indexed_videos / "a_plain.mkv")
    late = write_video_copy(built / "swim" / "clip1.mkv", indexed_videos / "b_late.mkv")
    ds = write_ds(tmp_path / "ds", [plain, late], [[1.0], [2.0]])
    moved = tmp_path / "moved"
    write_video_copy(moved / "a_first" / "extra.mkv", other_video)
    write_video_copy(moved / "b" / "dig" / "clip1.mkv", other_video)  # Decoy.
    write_video_copy(moved / "c" / "x" / "clip1.mkv", indexed_videos / "b_late.mkv")
    write_video_copy(moved / "d" / "renamed.mkv", indexed_videos / "a_plain.mkv")
    shutil.rmtree(built)
    goals = write_goals(tmp_path / "goals.npz", [basis(1), basis(0, 1)])
    result = report(cli, goals, ds, tmp_path / "r", "--top-k", "1", "--videos-root", moved)
    assert result.code == 0, result.err
    first, second = (goal["neighbours"][0] for goal in summary_of(tmp_path / "r")["goals"])
    assert (first["video"], first["video_shown"]) == (
        str(moved / "d" / "renamed.mkv"),
        "d/renamed.mkv",
    )
    assert (second["video"], second["video_shown"]) == (
        str(moved / "c" / "x" / "clip1.mkv"),
        "c/x/clip1.mkv",
    )
    assert strip_indices(tmp_path / "r" / first["strip"], 4)[0] == expected_frame(32)
    assert strip_indices(tmp_path / "r" / second["strip"], 4)[0] == expected_frame(64, LATE_FRAMES)
    page = PageParts.of(tmp_path / "r" / "goals" / "goal1.html")
    assert "c/x/clip1.mkv" in page.text
    # Without the moved one, only the decoy and the extra are there: no strip, and why.
    shutil.rmtree(moved / "d")
    shutil.rmtree(moved / "c")
    result = report(cli, goals, ds, tmp_path / "r", "--top-k", "1", "--videos-root", moved)
    assert result.code == 0, result.err
    first = summary_of(tmp_path / "r")["goals"][0]["neighbours"][0]
    assert first["strip"] is None and first["video"] is None
    assert (
        first["strip_problem"]
        == f"{plain} is no longer there, and no video under {moved} has its content"
    )
    assert f"warning: episode 0: {plain} is no longer there, and no video" in result.err
    assert "give --videos-root" not in result.err  # It was given.


def test_a_video_whose_content_changed_in_place_is_not_shown(cli, indexed_videos, tmp_path):
    video = write_video_copy(tmp_path / "v" / "clip.mkv", indexed_videos / "a_plain.mkv")
    ds = write_ds(tmp_path / "ds", [video], [[1.0]])
    shutil.copy(indexed_videos / "b_late.mkv", video)  # Replaced under the same name.
    goals = write_goals(tmp_path / "goals.npz", [basis(1)])
    result = report(cli, goals, ds, tmp_path / "r", "--top-k", "1")
    assert result.code == 0, result.err
    (neighbour,) = summary_of(tmp_path / "r")["goals"][0]["neighbours"]
    assert neighbour["strip"] is None
    assert neighbour["strip_problem"] == f"{video} holds other content than the build read"


def test_bad_input_is_one_line_and_exit_2(cli, tmp_path):
    rows = tmp_path / "rows.npz"
    np.savez(rows, video=angle_rows())
    good = write_goals(tmp_path / "goals.npz", [basis(1)])
    timed = tmp_path / "timed.npz"
    np.savez(timed, video=angle_rows(), episode=np.zeros(8, int), start_s=np.zeros(8))
    narrow = tmp_path / "narrow.npz"
    np.savez(narrow, goal=np.ones((2, 256), np.float32))
    small_rows = tmp_path / "small.npz"
    np.savez(small_rows, video=np.ones((4, 256), np.float32))
    wide_rows = tmp_path / "wide.npz"
    np.savez(wide_rows, video=np.ones((4, 600), np.float32))
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    (tmp_path / "afile").write_text("")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "summary.json").write_text('{"report": "rollout"}')
    cases = [
        (["--goals", narrow, "--data", rows], "goal has shape (2, 256), expected (M, 512)"),
        (["--goals", good, "--data", small_rows], "its video rows are 256-d, the goals of"),
        (["--goals", good, "--data", wide_rows], "its video rows are 600-d, the goals of"),
        (["--goals", good, "--data", rows, "--top-k", "9"], "--top-k 9 is more than the 8 rows"),
        (["--goals", good, "--data", rows, "--top-k", "0"], "--top-k"),
        (["--goals", good, "--data", rows, "--strip-frames", "17"], "--strip-frames"),
        (["--goals", good, "--data", tmp_path / "none.npz"], "file not found"),
        (
            ["--goals", good, "--data", timed, "--videos-root", tmp_path / "nowhere"],
            "no such directory",
        ),
        (["--goals", good, "--data", rows, "--videos-root", tmp_path], "no 'episode' column"),
        (
            ["--goals", good, "--data", rows, "--out", tmp_path / "busy"],
            "holds no earlier inspect report",
        ),
        (["--goals", good, "--data", rows, "--out", tmp_path / "afile"], "is not a directory"),
        (
            ["--goals", good, "--data", rows, "--out", tmp_path / "other"],
            "no earlier inspect report",
        ),
    ]
    for arguments, message in cases:
        if "--out" not in arguments:
            arguments = [*arguments, "--out", tmp_path / "report"]
        result = cli("inspect", *arguments)
        assert result.code == 2, (arguments, result.err)
        assert message in result.err, (arguments, result.err)
        assert len(result.err.strip().splitlines()) == 1, result.err
        assert "Traceback" not in result.err
    assert not (tmp_path / "report").exists()
    assert (tmp_path / "busy" / "notes.txt").read_text() == "mine"


def test_episodes_past_the_videos_root_are_refused(cli, indexed_videos, tmp_path):
    np.savez(
        tmp_path / "rows.npz",
        video=np.stack([basis(1)]),
        episode=np.array([2]),
        start_s=np.array([1.0]),
    )
    goals, rows = write_goals(tmp_path / "goals.npz", [basis(1)]), tmp_path / "rows.npz"
    result = report(
        cli, goals, rows, tmp_path / "r", "--top-k", "1", "--videos-root", indexed_videos
    )
    assert result.code == 2
    assert (
        f"{indexed_videos}: holds 2 videos, but {tmp_path / 'rows.npz'} has rows of episode 2"
        in result.err
    )


def test_an_earlier_report_is_replaced_whole(cli, tmp_path):
    np.savez(tmp_path / "rows.npz", video=angle_rows())
    three = write_goals(tmp_path / "three.npz", [basis(1), basis(0, 1), basis(1, 1)])
    one = write_goals(tmp_path / "one.npz", [basis(1)])
    assert report(cli, three, tmp_path / "rows.npz", tmp_path / "r").code == 0
    assert (tmp_path / "r" / "goals" / "goal2.html").is_file()
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "r").stat().st_mode & 0o777 == 0o777 & ~umask  # As mkdir makes it.
    assert report(cli, one, tmp_path / "rows.npz", tmp_path / "r").code == 0
    assert len(summary_of(tmp_path / "r")["goals"]) == 1
    assert sorted(p.name for p in (tmp_path / "r" / "goals").iterdir()) == ["goal0.html"]
    assert summary_of(tmp_path / "r")["task_reach"] is None  # The rows name no task.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.npz", "r", "rows.npz", "three.npz"]


def test_a_failed_report_leaves_the_earlier_one(cli, tmp_path, monkeypatch):
    from policy_bridge.inspect import figures

    np.savez(tmp_path / "rows.npz", video=angle_rows())
    goals = write_goals(tmp_path / "goals.npz", [basis(1)])
    assert report(cli, goals, tmp_path / "rows.npz", tmp_path / "r").code == 0
    before = {
        p.relative_to(tmp_path): p.read_bytes() for p in (tmp_path / "r").rglob("*") if p.is_file()
    }

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device", str(tmp_path / "r" / "map.png"))

    monkeypatch.setattr(figures, "write_map", full_disk)
    result = report(cli, goals, tmp_path / "rows.npz", tmp_path / "r")
    assert result.code != 0
    after = {
        p.relative_to(tmp_path): p.read_bytes() for p in (tmp_path / "r").rglob("*") if p.is_file()
    }
    assert after == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["goals.npz", "r", "rows.npz"]


def test_names_are_escaped_and_an_empty_out_is_taken(cli, tmp_path):
    np.savez(tmp_path / "rows.npz", video=angle_rows())
    tasks = ["dig <b>&</b>", "swim"]
    goals = write_goals(tmp_path / "goals.npz", [basis(1), basis(0, 1)], tasks,
                        ["/p/<i>.wav", "/p/s.wav"])  # fmt: skip
    (tmp_path / "r").mkdir()
    result = report(cli, goals, tmp_path / "rows.npz", tmp_path / "r")
    assert result.code == 0, result.err
    page = PageParts.of(tmp_path / "r" / "index.html")
    assert "dig <b>&</b>/<i>" in page.text  # Shown as text: the parser saw no such tags.
    assert page.tags <= {
        "html",
        "head",
        "meta",
        "title",
        "style",
        "body",
        "h1",
        "h2",
        "h3",
        "p",
        "code",
        "nav",
        "a",
        "img",
        "table",
        "tr",
        "th",
        "td",
        "div",
        "span",
    }


def test_a_row_of_an_episode_without_a_video_says_so(cli, indexed_videos, tmp_path):
    ds = write_ds(tmp_path / "ds", [indexed_videos / "a_plain.mkv"], [[1.0]])
    with np.load(shard_path(ds, 0)) as shard:
        arrays = dict(shard)
    np.savez(shard_path(ds, 0), **{**arrays, "episode": np.array([5])})  # No such episode.
    goals = write_goals(tmp_path / "goals.npz", [basis(1)])
    result = report(cli, goals, ds, tmp_path / "r", "--top-k", "1")
    assert result.code == 0, result.err
    (neighbour,) = summary_of(tmp_path / "r")["goals"][0]["neighbours"]
    assert (neighbour["strip"], neighbour["strip_problem"]) == (None, "episode 5 names no video")


def clip_frames_and_audio(path: Path):
    import av

    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    with av.open(str(path)) as container:
        rate = container.streams.audio[0].rate
        audio = np.concatenate([f.to_ndarray().reshape(-1) for f in container.decode(audio=0)])
    return frames, audio, rate


def test_each_window_plays_its_second_from_the_strips_clock(cli, indexed_videos, tmp_path):
    from policy_bridge.media.audio_io import decode_audio

    videos = [indexed_videos / "a_plain.mkv", indexed_videos / "b_late.mkv"]
    ds = write_ds(tmp_path / "ds", videos, [[1.0], [1.75]])
    wav = tmp_path / "prompts" / "dig" / "knock.wav"
    wav.parent.mkdir(parents=True)
    import soundfile

    soundfile.write(wav, np.zeros(1600, np.float32), 16000)
    goals = write_goals(tmp_path / "goals.npz", [basis(0, 1), basis(1)], ["dig", "dig"],
                        [str(wav), ""])  # fmt: skip
    result = report(cli, goals, ds, tmp_path / "r", "--top-k", "1")
    assert result.code == 0, result.err
    summary = summary_of(tmp_path / "r")
    (late,) = summary["goals"][0]["neighbours"]
    assert late["clip"] == "clips/row1.webm"
    frames, audio, rate = clip_frames_and_audio(tmp_path / "r" / late["clip"])
    # The window's 16 frames, as its embedding saw them: the first is the strip's first.
    assert len(frames) == 16
    shown = [decode_index(f) for f in frames]
    assert shown == [expected_frame(56 + t, LATE_FRAMES) for t in frame_offsets("floor")]
    assert shown[0] == strip_indices(tmp_path / "r" / late["strip"], 4)[0]
    # The audio: the window's second of the build's 16 kHz mono track, Opus-coded (48 kHz).
    built = decode_audio(videos[1]).waveform[28_000:44_000]
    heard = audio[:: rate // 16000][: len(built)]
    assert rate == 48000 and abs(len(audio) / rate - 1.0) < 0.05
    lag = np.argmax(np.correlate(heard[:4000], built[:4000], "full")) - 3999
    assert abs(lag) < 400  # Opus' delay is a few ms.
    # The prompt's own file plays beside the page, byte for byte.
    first, second = summary["goals"]
    assert first["prompt_audio"] == "prompts/goal0.wav" and second["prompt_audio"] is None
    assert (tmp_path / "r" / first["prompt_audio"]).read_bytes() == wav.read_bytes()
    page = PageParts.of(tmp_path / "r" / "goals" / "goal0.html")
    assert page.media == ["../prompts/goal0.wav", "../clips/row1.webm"]
    assert "../strips/row1.jpg" in page.links  # The strip links to its full-size image.
    # A goal made from a video has no prompt audio to play, though its file is there.
    visual = write_goals(tmp_path / "visual.npz", [basis(0, 1)], ["dig"], [str(videos[0])])
    result = report(cli, visual, ds, tmp_path / "rv", "--top-k", "1", "--no-clips")
    assert result.code == 0, result.err
    assert summary_of(tmp_path / "rv")["goals"][0]["prompt_audio"] is None
    assert not (tmp_path / "rv" / "prompts").exists()
    # --no-clips: no clip, the strips stay.
    result = report(cli, goals, ds, tmp_path / "r2", "--top-k", "1", "--no-clips")
    assert result.code == 0, result.err
    (late,) = summary_of(tmp_path / "r2")["goals"][0]["neighbours"]
    assert late["clip"] is None and late["strip"] == "strips/row1.jpg"
    assert not (tmp_path / "r2" / "clips").exists()


def test_the_top_k_shows_one_window_a_moment(cli, indexed_videos, tmp_path):
    # Five windows of one video, 0.25 s apart, nearest the goal in order; a second video's.
    video = indexed_videos / "a_plain.mkv"
    ds = write_ds(tmp_path / "ds", [video, indexed_videos / "b_late.mkv"],
                  [[0.5, 0.75, 1.0, 1.25, 1.5], [0.5]])  # fmt: skip
    goal = basis(1.0, 0.9, 0.8, 0.7, 0.6, 0.5)
    goals = write_goals(tmp_path / "goals.npz", [goal])
    result = report(cli, goals, ds, tmp_path / "r", "--top-k", "3", "--no-clips")
    assert result.code == 0, result.err
    (entry,) = summary_of(tmp_path / "r")["goals"]
    # 0.5 s kept; 0.75, 1.0 and 1.25 within a second of it; the other video's; then 1.5.
    assert [n["row"] for n in entry["neighbours"]] == [0, 4, 5]
    assert [n["row"] for n in entry["neighbours_moments"]] == [0, 4, 5]
    assert [n["row"] for n in entry["neighbours_raw"]] == [0, 1, 2]
    assert summary_of(tmp_path / "r")["shown"] == "moments"
    result = report(cli, goals, ds, tmp_path / "raw", "--top-k", "3", "--raw-ranking",
                    "--no-clips")  # fmt: skip
    assert result.code == 0, result.err
    raw = summary_of(tmp_path / "raw")
    assert raw["shown"] == "ranking"
    assert [n["row"] for n in raw["goals"][0]["neighbours"]] == [0, 1, 2]
    assert [n["row"] for n in raw["goals"][0]["neighbours_moments"]] == [0, 4, 5]
    assert [n["strip"] for n in raw["goals"][0]["neighbours"]] == [
        f"strips/row{r}.jpg" for r in (0, 1, 2)
    ]


def test_a_goal_whose_nearest_windows_are_one_moment_is_read_deeper(cli, indexed_videos, tmp_path):
    # 60 rows of one moment (the same window, again and again) rank first: the first reading
    # (16 rows a wanted moment) finds one moment, the deeper one the other video's row.
    ds = write_ds(tmp_path / "ds", [indexed_videos / "a_plain.mkv", indexed_videos / "b_late.mkv"],
                  [[1.0] * 60, [1.0]])  # fmt: skip
    goal = basis(*[1.0 - i / 100 for i in range(61)])
    goals = write_goals(tmp_path / "goals.npz", [goal])
    result = report(cli, goals, ds, tmp_path / "r", "--top-k", "2", "--no-clips", "--no-frames")
    assert result.code == 0, result.err
    (entry,) = summary_of(tmp_path / "r")["goals"]
    assert [n["row"] for n in entry["neighbours"]] == [0, 60]
    assert [n["row"] for n in entry["neighbours_raw"]] == [0, 1]


def test_bad_goals_and_rows_are_one_line_and_exit_2(cli, tmp_path):
    rows = tmp_path / "rows.npz"
    np.savez(rows, video=angle_rows())
    nan_rows = tmp_path / "nan_rows.npz"
    broken = angle_rows()
    broken[5, 0] = np.nan
    np.savez(nan_rows, video=broken)
    inf_rows = tmp_path / "inf_rows.npz"
    broken[5, 0] = np.inf
    np.savez(inf_rows, video=broken)
    good = write_goals(tmp_path / "good.npz", [basis(1)])
    empty = tmp_path / "empty.npz"
    np.savez(empty, goal=np.zeros((0, 512), np.float32))
    integer = tmp_path / "int.npz"
    np.savez(integer, goal=np.ones((1, 512), np.int64))
    zero = write_goals(tmp_path / "zero.npz", [basis(1), basis(0)])
    nan_goal = tmp_path / "nan_goal.npz"
    np.savez(nan_goal, goal=np.full((1, 512), np.nan, np.float32))
    odd = tmp_path / "odd.npz"
    np.savez(odd, goal=np.ones((1, 512), np.float32), modality=np.array(["smell"]))
    cases = [
        (empty, rows, "goal has shape (0, 512), expected (M, 512), M > 0"),
        (integer, rows, "goal is int64, not a float array"),
        (zero, rows, "goal 1 is all zeros"),
        (nan_goal, rows, "goal holds NaN or Inf"),
        (odd, rows, "modality 'smell' is not one of audio, text, visual"),
        (good, nan_rows, f"{nan_rows}: video row 5 holds NaN or Inf"),
        (good, inf_rows, f"{inf_rows}: video row 5 holds NaN or Inf"),
    ]
    for goals, data, message in cases:
        result = report(cli, goals, data, tmp_path / "report")
        assert result.code == 2, (goals, result.err)
        assert message in result.err, (goals, result.err)
        assert len(result.err.strip().splitlines()) == 1, result.err
    assert not (tmp_path / "report").exists()
    # A goal file that names no modality is not called an audio prompt.
    result = report(cli, good, rows, tmp_path / "report")
    assert result.code == 0, result.err
    assert summary_of(tmp_path / "report")["goals"][0]["modality"] == "unknown"


def test_zero_rows_are_flagged_and_an_unfinished_build_is_said(cli, indexed_videos, tmp_path):
    rows = angle_rows()
    rows[[3, 6]] = 0.0
    np.savez(tmp_path / "rows.npz", video=rows)
    goals = write_goals(tmp_path / "goals.npz", [basis(1)])
    result = report(cli, goals, tmp_path / "rows.npz", tmp_path / "r")
    assert result.code == 0, result.err
    summary = summary_of(tmp_path / "r")
    assert (summary["zero_row_count"], summary["zero_rows"]) == (2, [3, 6])
    assert "2 rows are all zeros (rows 3, 6)" in PageParts.of(tmp_path / "r" / "index.html").text
    assert not any("far from every window" in w for w in summary["warnings"])
    # A goal out of the rows' plane: its nearest window is at cosine 0, and the page says so.
    apart = write_goals(tmp_path / "apart.npz", [basis(0, 0, 1), basis(0.2, 0, 1)])
    result = report(cli, apart, tmp_path / "rows.npz", tmp_path / "far")
    assert result.code == 0, result.err
    far = f"the highest is {0.2 / math.sqrt(1.04):.3f}): the goals are far from every window"
    assert f"every goal's nearest window is at a cosine below 0.5 ({far}" in result.err
    ds = write_ds(tmp_path / "ds", [indexed_videos / "a_plain.mkv"], [[1.0]])
    manifest = json.loads((ds / "manifest.json").read_text())
    manifest["sources"].append(
        {"path": str(indexed_videos / "b_late.mkv"), "episode": 1, "status": "pending",
         "size": 1, "hash": "h1"}
    )  # fmt: skip
    (ds / "manifest.json").write_text(json.dumps(manifest))
    result = report(cli, goals, ds, tmp_path / "r2", "--top-k", "1", "--no-clips")
    assert result.code == 0, result.err
    warning = f"warning: {ds}: its build has not finished (1 videos pending)"
    assert result.err.count(warning) == 1


def test_shards_still_building_are_not_sent_to_the_merge(cli, tmp_path):
    folder = tmp_path / "DS"
    folder.mkdir()
    source = {"path": "/v/a.mkv", "episode": 0, "status": "pending", "hash": "h", "size": 1}
    (folder / "manifest.shard-0-of-3.json").write_text(json.dumps({"sources": [source, source]}))
    done = {**source, "status": "done", "rows": 4}
    (folder / "manifest.shard-1-of-3.json").write_text(json.dumps({"sources": [done]}))
    goals = write_goals(tmp_path / "goals.npz", [basis(1)])
    result = report(cli, goals, folder, tmp_path / "r")
    assert result.code == 2
    assert result.err.strip() == (
        f"error: {folder}: holds the shards of a split build that has not finished (shard 0 "
        "of 3: 2 videos pending; shard 2 of 3 not started); once every shard has finished, "
        f"join them with steve-audio merge-dataset {folder} --out {folder}"
    )
    (folder / "manifest.shard-0-of-3.json").write_text(json.dumps({"sources": [done, source]}))
    (folder / "manifest.shard-2-of-3.json").write_text("{damaged")  # Left to the merge to name.
    result = report(cli, goals, folder, tmp_path / "r")
    assert "(shard 0 of 3: 1 videos pending); once every shard" in result.err
    (folder / "manifest.shard-0-of-3.json").write_text(json.dumps({"sources": [done]}))
    (folder / "manifest.shard-2-of-3.json").write_text(json.dumps({"sources": [done]}))
    result = report(cli, goals, folder, tmp_path / "r")
    assert result.code == 2 and "has not finished" not in result.err
    assert f"merge-dataset {folder} --out {folder}" in result.err
