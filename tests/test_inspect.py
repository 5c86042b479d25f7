"""``steve-audio inspect`` through the CLI: the reported neighbours of hand-built embeddings,
strips of frame-index videos checked frame by frame, the task confusion of planted goals, the
HTML parsed, refusals, replacing a report, and a real browser's screenshot where one is
installed. The numbers alone are in tests/test_inspect_numbers.py."""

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
from jaxclip.fileio import save_npz_atomic
from policy_bridge.inspect.figures import STRIP_GAP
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


def test_the_report_shows_the_task_confusion_and_every_goal(cli, tmp_path):
    goals, tasks = planted_goals()
    files = [f"/prompts/{t}/{n}.wav" for n, t in enumerate(tasks)]
    path = write_goals(tmp_path / "goals.npz", goals, tasks, files)
    np.savez(tmp_path / "rows.npz", video=angle_rows())
    result = report(cli, path, tmp_path / "rows.npz", tmp_path / "r")
    assert result.code == 0, result.err
    summary = summary_of(tmp_path / "r")
    assert summary["task_confusion"] == [
        {"task": "A", "goals": 3, "confused": 1, "confused_with": "B", "share": 1 / 3},
        {"task": "B", "goals": 2, "confused": 2, "confused_with": "A", "share": 1.0},
        {"task": "C", "goals": 1, "confused": 1, "confused_with": "B", "share": 1.0},
    ]
    assert [g["label"] for g in summary["goals"]] == ["A/0", "A/1", "A/2", "B/3", "B/4", "C/5"]
    np.testing.assert_allclose(summary["goal_cosines"][0][3], math.cos(math.radians(5)), atol=1e-6)
    page = PageParts.of(tmp_path / "r" / "index.html")
    for label in ["A/0", "B/4", "C/5"]:
        assert label in page.text
    assert "33 %" in page.text and "100 %" in page.text
    for source in page.images:
        assert (tmp_path / "r" / source).is_file(), source
    assert {"goal_cosines.png", "map.png", "histograms/goal5.png"} <= set(page.images)


class PageParts(HTMLParser):
    """The text and the image sources of a page, by the standard library's parser."""

    def __init__(self):
        super().__init__()
        self.images, self.chunks, self.tags = [], [], set()

    def handle_starttag(self, tag, attributes):
        self.tags.add(tag)
        if tag == "img":
            self.images.append(dict(attributes)["src"])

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


def write_ds(folder: Path, videos: list[Path], starts: list[list[float]], sampling="floor"):
    """A DS/ by hand: one shard per video with rows at ``starts``; each row's video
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
                "hash": f"h{episode}",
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
    assert second["neighbours"][0]["strip"] == "strips/goal1_0.jpg"
    page = PageParts.of(tmp_path / "r" / "index.html")
    assert f"{moved} is no longer there" in page.text
    assert "strips/goal1_0.jpg" in page.images and "strips/goal0_0.jpg" not in page.images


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
    assert (tmp_path / "r" / "histograms" / "goal2.png").is_file()
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "r").stat().st_mode & 0o777 == 0o777 & ~umask  # As mkdir makes it.
    assert report(cli, one, tmp_path / "rows.npz", tmp_path / "r").code == 0
    assert len(summary_of(tmp_path / "r")["goals"]) == 1
    assert sorted(p.name for p in (tmp_path / "r" / "histograms").iterdir()) == ["goal0.png"]
    assert summary_of(tmp_path / "r")["task_confusion"] is None  # One task: nothing to compare.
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


def test_read_strips_decodes_each_video_once_and_keeps_their_order(indexed_videos, tmp_path):
    from policy_bridge.inspect.strips import read_strips

    plain, late = indexed_videos / "a_plain.mkv", indexed_videos / "b_late.mkv"
    windows = [(plain, 2.0), (tmp_path / "gone.mkv", 1.0), (late, 1.0), (plain, 1.0)]
    done = []
    strips = read_strips(windows, "floor", "linear", count=2, on_video=lambda: done.append(1))
    assert len(done) == 3  # Three videos, one of them twice.
    assert strips[1].frames is None
    assert strips[1].problem == f"{tmp_path / 'gone.mkv'} is no longer there"
    assert strips[1].ticks.tolist() == [32, 63]
    for strip, start, times in ((strips[0], 2.0, None), (strips[2], 1.0, LATE_FRAMES),
                                (strips[3], 1.0, None)):  # fmt: skip
        assert strip.problem is None
        ticks = [round(start * 32), round(start * 32) + 31]
        assert strip.ticks.tolist() == ticks
        assert [decode_index(f) for f in strip.frames] == [expected_frame(t, times) for t in ticks]


def test_strips_are_resized_as_the_build_resized(indexed_videos):
    """A DS/ built with --resize area shows its strips resized by area, as its rows were."""
    from policy_bridge.inspect.strips import read_strips
    from policy_bridge.media.video import timeline_frames

    video = indexed_videos / "a_plain.mkv"
    (area,) = read_strips([(video, 1.0)], "floor", "area", count=1)
    (linear,) = read_strips([(video, 1.0)], "floor", "linear", count=1)
    ((_, built),) = list(timeline_frames(video, [32], resize="area"))
    np.testing.assert_array_equal(area.frames[0], built)
    assert not np.array_equal(area.frames[0], linear.frames[0])


def test_the_rows_a_report_reads(indexed_videos, tmp_path):
    from jaxclip.data.row_shards import RowShards
    from jaxclip.errors import UserInputError
    from policy_bridge.inspect.rows import WindowRows, load_window_rows

    def refusal(data, *args):
        with pytest.raises(UserInputError) as error:
            load_window_rows(data, *args)
        return str(error.value)

    expected = "expected (N, D) with N > 0"
    cases = {
        "audio_only.npz": (
            {"task": np.zeros(2), "audio": np.zeros((2, 3))},
            "no 'video' rows (found: audio, task)",
        ),
        "no_rows.npz": ({"video": np.zeros((0, 512))}, f"video has shape (0, 512), {expected}"),
        "flat.npz": ({"video": np.zeros(512)}, f"video has shape (512,), {expected}"),
        "short.npz": (
            {"video": np.zeros((3, 512)), "episode": np.zeros(2)},
            "episode has shape (2,), expected (3,)",
        ),
    }
    for name, (arrays, message) in cases.items():
        np.savez(tmp_path / name, **arrays)
        assert refusal(tmp_path / name) == f"{tmp_path / name}: {message}"
    import torch

    torch.save({}, tmp_path / "empty.pt")  # A dict of no tensors at all.
    assert (
        refusal(tmp_path / "empty.pt")
        == f"{tmp_path / 'empty.pt'}: no 'video' rows (found: nothing)"
    )
    np.savez(tmp_path / "late.npz", video=np.zeros((1, 512)), episode=np.array([4]), start_s=[0.0])
    assert refusal(tmp_path / "late.npz", indexed_videos) == (
        f"{indexed_videos}: holds 2 videos, but {tmp_path / 'late.npz'} has rows of episode 4; "
        "give the --videos that built it"
    )
    # Frames need an episode and a start: with either alone, or told not to, there are none.
    for columns in ({"episode": np.zeros(1, int)}, {"start_s": np.zeros(1)}):
        np.savez(tmp_path / "part.npz", video=np.zeros((1, 512)), **columns)
        rows = load_window_rows(
            tmp_path / "part.npz", indexed_videos if "episode" in columns else None
        )
        assert rows.videos is None and rows.source(0) == (None, None)
    np.savez(tmp_path / "timed.npz", video=np.zeros((1, 512)), episode=[0], start_s=[1.5])
    assert load_window_rows(tmp_path / "timed.npz", indexed_videos, frames=False).videos is None
    assert WindowRows(np.zeros((1, 512)), None, np.zeros(1), None, {0: Path("v")}).source(0) == (
        None,
        None,
    )
    # A DS/: its rows mapped, its build's settings, each default where the manifest has none.
    ds = write_ds(tmp_path / "ds", [indexed_videos / "a_plain.mkv"], [[1.0]], "stride")
    manifest = json.loads((ds / "manifest.json").read_text())
    manifest["settings"]["resize"] = "area"
    (ds / "manifest.json").write_text(json.dumps(manifest))
    rows = load_window_rows(ds)
    assert isinstance(rows.video, RowShards)
    assert (rows.sampling, rows.resize) == ("stride", "area")
    assert rows.source(0) == (indexed_videos / "a_plain.mkv", 1.0)
    manifest["settings"] = {}
    (ds / "manifest.json").write_text(json.dumps(manifest))
    assert (load_window_rows(ds).sampling, load_window_rows(ds).resize) == ("floor", "linear")
