"""The rows an inspect report reads (``policy_bridge.inspect.rows``), on files written by hand:
refusals, the columns that give frames, a DS/'s settings and record, and videos numbered as a
build numbers them. The videos here are empty files with video names (rows never decode one),
so these run in milliseconds."""

import json
from pathlib import Path

import numpy as np
import pytest

from experiments.cli.arguments import flag_of
from tests.test_inspect import write_ds


@pytest.fixture
def named_videos(tmp_path) -> Path:
    """A folder of two files a build's search takes for videos."""
    root = tmp_path / "videos"
    root.mkdir()
    for name, content in (("a_plain.mkv", b"plain"), ("b_late.mkv", b"late!!")):
        (root / name).write_bytes(content)
    return root


def test_the_rows_a_report_reads(named_videos, tmp_path):
    from jaxclip.data.row_shards import RowShards
    from jaxclip.errors import UserInputError
    from policy_bridge.inspect.rows import WindowRows, load_window_rows

    def refusal(data, *args):
        with pytest.raises(UserInputError) as error:
            load_window_rows(data, *args)
        return error.value.render(flag_of)  # As the command line shows it.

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
    assert refusal(tmp_path / "late.npz", named_videos) == (
        f"{named_videos}: holds 2 videos, but {tmp_path / 'late.npz'} has rows of episode 4; "
        "give the --videos that built it"
    )
    # Frames need an episode and a start: with either alone, or told not to, there are none.
    for columns in ({"episode": np.zeros(1, int)}, {"start_s": np.zeros(1)}):
        np.savez(tmp_path / "part.npz", video=np.zeros((1, 512)), **columns)
        rows = load_window_rows(
            tmp_path / "part.npz", named_videos if "episode" in columns else None
        )
        assert not rows.has_frames and rows.recorded is None and rows.numbered is None
    np.savez(tmp_path / "timed.npz", video=np.zeros((1, 512)), episode=[0], start_s=[1.5])
    assert not load_window_rows(tmp_path / "timed.npz", named_videos, frames=False).has_frames
    numbered = load_window_rows(tmp_path / "timed.npz", named_videos)
    assert numbered.has_frames and numbered.place(0) == (0, 1.5)
    assert numbered.root == named_videos
    (only,) = numbered.find_videos([0]).values()
    assert (only.path, only.verified) == (named_videos / "a_plain.mkv", False)
    assert WindowRows(np.zeros((1, 512)), None, np.zeros(1), None).place(0) == (None, 0.0)
    # A DS/: its rows mapped, its build's settings, each default where the manifest has none.
    ds = write_ds(tmp_path / "ds", [named_videos / "a_plain.mkv"], [[1.0]], "stride")
    manifest = json.loads((ds / "manifest.json").read_text())
    manifest["settings"]["resize"] = "area"
    (ds / "manifest.json").write_text(json.dumps(manifest))
    rows = load_window_rows(ds)
    assert isinstance(rows.video, RowShards)
    assert (rows.sampling, rows.resize) == ("stride", "area")
    assert rows.place(0) == (0, 1.0) and rows.root == named_videos
    assert rows.find_videos([0])[0].path == named_videos / "a_plain.mkv"
    manifest["settings"] = {}
    (ds / "manifest.json").write_text(json.dumps(manifest))
    assert (load_window_rows(ds).sampling, load_window_rows(ds).resize) == ("floor", "linear")


def test_a_ds_records_its_videos_and_what_is_unfinished(named_videos, tmp_path):
    from policy_bridge.inspect.rows import load_window_rows

    videos = [named_videos / "a_plain.mkv", named_videos / "b_late.mkv"]
    ds = write_ds(tmp_path / "ds", videos, [[1.0, 1.25], [2.0]])
    manifest = json.loads((ds / "manifest.json").read_text())
    manifest["settings"]["audio_stream"] = 1
    manifest["sources"].append(
        {"path": "/else/c.mkv", "episode": 2, "status": "pending", "size": 3, "hash": "h"}
    )
    manifest["sources"].append(
        {"path": "/else/d.mkv", "episode": 3, "status": "skipped", "size": None, "hash": None,
         "reason": "not a video"}
    )  # fmt: skip
    (ds / "manifest.json").write_text(json.dumps(manifest))
    rows = load_window_rows(ds)
    assert (rows.unfinished, rows.audio_stream, len(rows), rows.dim) == (1, 1, 3, 512)
    assert sorted(rows.recorded) == [0, 1]  # Only finished sources have rows.
    assert rows.recorded[1].path == videos[1] and rows.recorded[1].size == 6
    assert rows.root == named_videos and rows.numbered is None and rows.has_frames
    assert rows.place(2) == (1, 2.0) and rows.task == ["a_plain", "a_plain", "b_late"]
    # Moved: the DS/'s record stays, searched under the new folder.
    moved = load_window_rows(ds, tmp_path)
    assert moved.recorded == rows.recorded and moved.videos_root == tmp_path
    assert moved.root == tmp_path
    assert not load_window_rows(ds, frames=False).has_frames
    # A list file's folder is the root its paths are shown from.
    listing = tmp_path / "list.txt"
    listing.write_text("videos/b_late.mkv\n")
    np.savez(tmp_path / "rows.npz", video=np.ones((2, 4)), episode=[0, 0], start_s=[1.0, 2.0])
    listed = load_window_rows(tmp_path / "rows.npz", listing)
    assert listed.numbered == [tmp_path / "videos" / "b_late.mkv"] and listed.root == tmp_path


def test_the_root_of_videos_in_several_folders_is_their_common_folder(tmp_path):
    from policy_bridge.inspect.rows import WindowRows
    from policy_bridge.inspect.videos import RecordedVideo

    recorded = {
        0: RecordedVideo(tmp_path / "a" / "dig" / "1.mkv", 1, "x"),
        1: RecordedVideo(tmp_path / "a" / "swim" / "deep" / "2.mkv", 1, "y"),
    }
    rows = WindowRows(np.zeros((1, 4)), np.zeros(1, int), np.zeros(1), None, recorded)
    assert rows.root == tmp_path / "a"
    assert WindowRows(np.zeros((1, 4)), None, None, None).root is None


def test_defaults_and_refusals_of_numbered_rows(named_videos, tmp_path):
    from jaxclip.errors import UserInputError
    from policy_bridge.inspect.rows import WindowRows, load_window_rows

    np.savez(tmp_path / "plain.npz", video=np.ones((2, 4)))
    with pytest.raises(UserInputError) as error:
        load_window_rows(tmp_path / "plain.npz", named_videos)
    assert (
        str(error.value)
        == f"{tmp_path / 'plain.npz'}: no 'episode' column to find each row's video by"
    )
    np.savez(tmp_path / "two.npz", video=np.ones((1, 4)), episode=[2], start_s=[0.0])
    with pytest.raises(UserInputError) as error:  # Episodes 0 and 1 only: 2 is one too many.
        load_window_rows(tmp_path / "two.npz", named_videos)
    assert "holds 2 videos, but" in str(error.value)
    np.savez(tmp_path / "one.npz", video=np.ones((1, 4)), episode=[1], start_s=[0.5])
    rows = load_window_rows(tmp_path / "one.npz", named_videos)
    assert (rows.unfinished, rows.audio_stream, rows.sampling, rows.resize) == (
        0,
        0,
        "floor",
        "linear",
    )
    assert rows.numbered == [named_videos / "a_plain.mkv", named_videos / "b_late.mkv"]
    only = WindowRows(np.zeros((1, 4)), np.array([3]), None, None)
    assert only.place(0) == (3, None) and not only.has_frames


def test_a_moved_ds_finds_its_videos_under_the_given_folder(named_videos, tmp_path):
    import shutil

    from policy_bridge.inspect.rows import load_window_rows

    ds = write_ds(tmp_path / "ds", [named_videos / "a_plain.mkv"], [[1.0]])
    assert load_window_rows(ds).audio_stream == 0  # The manifest names no audio stream.
    shutil.move(named_videos, tmp_path / "moved")
    assert load_window_rows(ds).find_videos([0])[0].path is None
    found = load_window_rows(ds, tmp_path / "moved").find_videos([0])[0]
    assert found.path == tmp_path / "moved" / "a_plain.mkv" and found.verified
