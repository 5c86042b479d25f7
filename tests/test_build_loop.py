"""The build loop, in this process with stub encoders: what it writes for each video, what a
rerun does, a shard's build, and the refusals at its ends.

Oracles that are not the code under test: the windows, ticks and encoder calls of videos of
known length worked out by hand (2.6 s at 30 fps with 16-bit PCM audio, 0.5 s skipped: windows
at 0.5, 0.75, 1.0, 1.25 and 1.5 s; their floor-sampled ticks are the 31 even ones 16-76 and
the 5 odd ones 47-79, 36 frames encoded a video), and the stub encoders' reports of which
frames and which audio a row holds.
"""

import json
import types
from pathlib import Path

import numpy as np
import pytest

from experiments.synthetic_video import write_video
from jaxclip.data.dataset_dir import load_dataset_dir, shard_path
from jaxclip.errors import UserInputError
from jaxclip.runlock import lock_run_dir
from policy_bridge.dataset.build import BuildSettings, build_dataset, video_rows
from policy_bridge.dataset.manifest import Shard
from policy_bridge.dataset.window_encoder import EncoderCalls, WindowEncoder
from tests.stub_encoders import FrameIndexVideoEncoder, ToneReportingAST, reported_frames

STARTS = [0.5, 0.75, 1.0, 1.25, 1.5]
FRAMES_A_VIDEO = 36
SETTINGS = BuildSettings(skip_seconds=0.5)
ENCODERS = {"ast": {"hash": "a"}, "mineclip": {"hash": "m"}}


@pytest.fixture(scope="module")
def encoder():
    return WindowEncoder(FrameIndexVideoEncoder(), ToneReportingAST())


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("loop")
    pcm = {"audio_codec": "pcm_s16le"}
    write_video(root / "cave" / "a.mkv", 2.6, seed=1, **pcm)
    write_video(root / "forest" / "b.mkv", 2.6, seed=2, rotation=90, **pcm)
    write_video(root / "forest" / "short.mkv", 1.2, seed=3, **pcm)
    return root


def videos(folder):
    return [folder / "cave" / "a.mkv", folder / "forest" / "short.mkv", folder / "forest" / "b.mkv"]


def manifest_on_disk(out, name="manifest.json"):
    return json.loads((out / name).read_text())


def test_a_build_writes_a_shard_a_video_and_records_each(encoder, folder, tmp_path, capsys):
    out = tmp_path / "DS"
    settings = BuildSettings(skip_seconds=0.5, task_from_folder=True)
    report = build_dataset(videos(folder), encoder, out, settings, ENCODERS)
    assert (report.built, report.checked, report.rebuilt) == (2, 0, [])
    manifest = manifest_on_disk(out)
    assert manifest == report.manifest
    assert [s["status"] for s in manifest["sources"]] == ["done", "skipped", "done"]
    assert manifest["sources"][1]["reason"].startswith("too short")
    assert [s.get("rows") for s in manifest["sources"]] == [5, None, 5]
    assert [s.get("frames_encoded") for s in manifest["sources"]] == [36, None, 36]
    assert (manifest["rows"], manifest["frames_encoded_per_window"]) == (10, 7.2)
    assert manifest["settings"] == {**vars(settings)} and manifest["encoders"] == ENCODERS
    assert manifest["sources"][2]["video"]["rotation"] == 90
    assert manifest["sources"][0]["windows_dropped"] == 0
    lock_run_dir(out).release()  # The build let go of its lock.
    for episode, task in ((0, "cave"), (2, "forest")):
        shard = dict(np.load(shard_path(out, episode)))
        assert shard["episode"].dtype == np.int32 and shard["episode"].tolist() == [episode] * 5
        assert shard["start_s"].dtype == np.float32
        np.testing.assert_allclose(shard["start_s"], STARTS)
        assert shard["task"].tolist() == [task] * 5
        ticks = np.round(shard["start_s"] * 32).astype(int)[:, None] + np.array(
            [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 31]
        )
        np.testing.assert_array_equal(reported_frames(shard), np.floor((ticks / 32 + 1e-6) * 30))
    assert not shard_path(out, 1).exists()
    err = capsys.readouterr().err
    assert f"warning: {videos(folder)[1]}: skipped: too short" in err
    assert f"warning: {videos(folder)[2]}: its display matrix turns the picture 90 degrees" in err
    assert "already done" not in err
    rows = load_dataset_dir(out)
    assert rows["episode"].tolist() == [0] * 5 + [2] * 5


def test_a_rerun_checks_the_shards_rewrites_nothing_and_rebuilds_a_lost_one(
    encoder, folder, tmp_path, capsys
):
    out = tmp_path / "DS"
    build_dataset(videos(folder), encoder, out, SETTINGS, ENCODERS)
    built = [out / "manifest.json", *sorted((out / "shards").iterdir())]
    written = {p: p.read_bytes() for p in built}  # The lock is taken anew by every run.
    stamps = {p: p.stat().st_mtime_ns for p in written}
    capsys.readouterr()
    again = build_dataset(videos(folder), encoder, out, SETTINGS, ENCODERS)
    assert (again.built, again.checked, again.rebuilt) == (0, 2, [])
    assert {p: p.stat().st_mtime_ns for p in written} == stamps  # Nothing rewritten.
    shard_path(out, 2).unlink()
    lost = build_dataset(videos(folder), encoder, out, SETTINGS, ENCODERS)
    assert (lost.built, lost.checked, lost.rebuilt) == (1, 1, [str(videos(folder)[2])])
    assert shard_path(out, 2).read_bytes() == written[shard_path(out, 2)]
    err = capsys.readouterr().err
    assert "build-dataset: 1 videos already done, 1 to go" in err
    assert manifest_on_disk(out)["rows"] == 10


def test_a_shard_builds_its_episodes_into_its_own_manifest(encoder, folder, tmp_path, capsys):
    out = tmp_path / "DS"
    report = build_dataset(videos(folder), encoder, out, SETTINGS, ENCODERS, shard=Shard(1, 2))
    assert report.built == 0  # Its one video, short.mkv, gives no window.
    manifest = manifest_on_disk(out, "manifest.shard-1-of-2.json")
    assert [s["episode"] for s in manifest["sources"]] == [1]
    assert manifest["shard"]["index"] == 1 and manifest["shard"]["count"] == 2
    assert manifest["shard"]["videos"] == 3
    assert [entry[0] for entry in manifest["shard"]["video_list"]] == list(map(str, videos(folder)))
    assert not (out / "manifest.json").exists()  # A shard leaves the joining to the merge.
    again = build_dataset(videos(folder), encoder, out, SETTINGS, ENCODERS, shard=Shard(1, 2))
    assert again.built == 0 and again.manifest == manifest  # Its own, read as shard 1's.
    first = build_dataset(videos(folder), encoder, out, SETTINGS, ENCODERS, shard=Shard(0, 2))
    assert first.built == 2
    assert [s["episode"] for s in first.manifest["sources"]] == [0, 2]
    empty = build_dataset(videos(folder)[:1], encoder, tmp_path / "E", SETTINGS, ENCODERS,
                          shard=Shard(1, 2))  # fmt: skip
    assert empty.built == 0
    alone = manifest_on_disk(tmp_path / "E", "manifest.shard-1-of-2.json")
    assert alone["sources"] == [] and alone["shard"]["videos"] == 1
    assert "shard 1 of 2: no videos to build (2 shards for 1 videos)" in capsys.readouterr().err


def test_a_build_that_gives_no_window_keeps_nothing(encoder, folder, tmp_path):
    out = tmp_path / "DS"
    with pytest.raises(UserInputError) as raised:
        build_dataset([folder / "forest" / "short.mkv"], encoder, out, SETTINGS, ENCODERS)
    assert str(raised.value) == (
        f"{out}: no video gave a window (see the warnings above); nothing was kept"
    )
    assert not out.exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserInputError, match="file: exists and is not a directory; use a new"):
        build_dataset(videos(folder), encoder, tmp_path / "file", SETTINGS, ENCODERS)


def test_video_rows_decode_and_encode_one_video_here(encoder, folder):
    from policy_bridge.dataset.decode import prepare_video

    path = folder / "cave" / "a.mkv"
    calls = EncoderCalls()
    rows, streams = video_rows(encoder, path, 4, "cave", SETTINGS, calls)
    assert sorted(rows) == ["audio", "episode", "start_s", "task", "video"]
    assert rows["episode"].tolist() == [4] * 5 and rows["task"].tolist() == ["cave"] * 5
    np.testing.assert_allclose(rows["start_s"], STARTS)
    assert (calls.frames, calls.windows) == (FRAMES_A_VIDEO, 5)
    assert rows["audio"].shape == (5, 527) and rows["video"].shape == (5, 512)
    assert streams == prepare_video(path, SETTINGS).streams
    untagged, _ = video_rows(encoder, path, 0, None, SETTINGS, EncoderCalls())
    assert "task" not in untagged


def test_a_build_in_a_new_nested_folder_takes_no_workers_and_names_its_tool(
    encoder, folder, tmp_path, monkeypatch, capsys
):
    import jaxclip
    from policy_bridge.dataset import build as build_module
    from policy_bridge.dataset import decode
    from policy_bridge.dataset.sources import VideoList

    monkeypatch.setattr(decode, "start_workers", lambda *a: pytest.fail("workers started"))
    crashes = []
    monkeypatch.setattr(build_module, "crash_point", lambda *where: crashes.append(where))
    clock = iter(100.0 + 0.25 * np.arange(10))  # A quarter of a second a video, by hand.
    fake_time = types.SimpleNamespace(perf_counter=lambda: float(next(clock)))
    monkeypatch.setattr(build_module, "time", fake_time)  # The build's clock, no other.
    out = tmp_path / "new" / "deeper" / "DS"
    skipped = [{"path": "/v/loop", "reason": "a link back up"}]
    found = VideoList(videos(folder), skipped_folders=skipped)
    build_dataset(found, encoder, out, SETTINGS, ENCODERS)
    manifest = manifest_on_disk(out)
    assert (manifest["tool"], manifest["version"]) == ("steve-audio", jaxclip.__version__)
    assert manifest["skipped_folders"] == skipped
    assert crashes == [("shard-written", 0), ("shard-written", 2)]
    assert "task" not in np.load(shard_path(out, 0)).files
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("build-")]
    assert lines[-1].startswith("build-dataset: 3/3 video, ")
    assert lines[-1].endswith(", windows=10, windows/s=13.3")  # 10 windows in 0.75 s.
    rotated = videos(folder)[2]
    nested = tmp_path / "another" / "DS"
    build_dataset(videos(folder), encoder, nested, SETTINGS, ENCODERS, shard=Shard(0, 2))
    assert (nested / "manifest.shard-0-of-2.json").is_file()
    assert (nested / ".lock.shard-0-of-2").is_file() and not (nested / ".lock").exists()
    assert (
        f"warning: {rotated}: its display matrix turns the picture 90 degrees; its frames are "
        "used as stored, unrotated (re-encode it with ffmpeg, which applies the rotation, to "
        "train on what a player shows)"
    ) in capsys.readouterr().err


def test_a_build_killed_mid_video_leaves_a_manifest_of_pending_sources(
    encoder, folder, tmp_path, monkeypatch
):
    from policy_bridge.dataset import build as build_module

    def killed(*arguments):
        raise KeyboardInterrupt

    monkeypatch.setattr(build_module, "encode_rows", killed)
    out = tmp_path / "DS"
    with pytest.raises(KeyboardInterrupt):
        build_dataset(videos(folder), encoder, out, SETTINGS, ENCODERS)
    manifest = manifest_on_disk(out)
    assert [s["status"] for s in manifest["sources"]] == ["pending"] * 3
    assert manifest["rows"] == 0


def test_a_build_whose_videos_are_all_unusable_from_the_start_keeps_nothing(
    encoder, tmp_path, capsys
):
    gone = tmp_path / "gone.mkv"
    gone.symlink_to(tmp_path / "nowhere.mkv")
    out = tmp_path / "DS"
    with pytest.raises(UserInputError, match="no video gave a window"):
        build_dataset([gone], encoder, out, SETTINGS, ENCODERS)
    assert not out.exists()
    assert "skipped: a dangling symbolic link" in capsys.readouterr().err


def test_a_shard_waits_for_another_shards_check_before_its_own(encoder, folder, tmp_path):
    import threading
    import time

    from policy_bridge.dataset.build import BUILD_CHECK_LOCK

    out = tmp_path / "DS"
    out.mkdir()
    held = lock_run_dir(out, lock_file=BUILD_CHECK_LOCK)
    timer = threading.Timer(0.5, held.release)
    started = time.perf_counter()
    timer.start()
    report = build_dataset(videos(folder)[:1], encoder, out, SETTINGS, ENCODERS,
                           shard=Shard(0, 2))  # fmt: skip
    timer.join()
    assert report.built == 1 and time.perf_counter() - started >= 0.5
    rerun = build_dataset(videos(folder)[:1], encoder, out, SETTINGS, ENCODERS,
                          shard=Shard(0, 2))  # fmt: skip
    assert (rerun.built, rerun.checked) == (0, 1)  # Its own manifest, read as shard 0's.
