"""build-dataset, split and train-clip on damaged, duplicated and odd inputs, through the CLI:
no false "wrote", no copy of a video on two sides of a split, no corrupt row trained on, no
stuck DS/, no traceback."""

import json
import os
import shutil
import zipfile

import numpy as np
import pytest

from experiments.synthetic_video import write_video
from jaxclip.data.dataset_dir import shard_path
from jaxclip.fileio import file_digest
from tests import test_dataset
from tests.conftest import SMALL_NET, assert_clean_failure
from tests.test_dataset import build_args

media = test_dataset.media  # The encoders and short videos of test_dataset, as a fixture here.


def manifest_of(out):
    return json.loads((out / "manifest.json").read_text())


def by_name(manifest):
    return {os.path.basename(s["path"]): s for s in manifest["sources"]}


def tree_bytes(folder):
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def flip_data_byte(path, member="audio.npy"):
    """Flips one byte inside ``member``'s array data (not its header), as a bad disk would:
    the zip still opens, the array still maps, only the CRC can tell."""
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(member)
    raw = bytearray(path.read_bytes())
    name_size, extra_size = np.frombuffer(raw[info.header_offset + 26 :][:4], "<u2")
    data_start = info.header_offset + 30 + int(name_size) + int(extra_size)
    raw[data_start + info.file_size - 5] ^= 0xFF  # Well past the .npy header.
    path.write_bytes(bytes(raw))


@pytest.fixture
def videos(media, tmp_path):
    """Three videos, the last a byte-for-byte copy of the first under another name."""
    folder = tmp_path / "videos"
    folder.mkdir()
    shutil.copy(media["videos"] / "cave" / "b.mkv", folder / "a.mkv")
    shutil.copy(media["videos"] / "cave" / "d.mp4", folder / "b.mp4")
    shutil.copy(folder / "a.mkv", folder / "c_copy.mkv")
    return folder


def test_a_copy_of_a_video_is_one_source_listed_as_a_duplicate(cli, media, videos, tmp_path):
    out = tmp_path / "DS"
    result = cli(*build_args(media, out, videos=videos))
    assert result.code == 0, result.err
    assert "c_copy.mkv: the same content as" in result.err
    sources = by_name(manifest_of(out))
    assert file_digest(videos / "c_copy.mkv") == sources["a.mkv"]["hash"]  # The oracle.
    assert sources["c_copy.mkv"]["status"] == "duplicate"
    assert sources["c_copy.mkv"]["duplicate_of"] == sources["a.mkv"]["episode"] == 0
    assert "rows" not in sources["c_copy.mkv"] and not shard_path(out, 2).exists()
    assert "1 duplicates left out" in result.err


def test_split_keeps_copies_of_one_video_on_one_side(cli, media, videos, tmp_path):
    """A DS/ built before copies were left out holds both as finished episodes."""
    out = tmp_path / "DS"
    assert cli(*build_args(media, out, videos=videos)).code == 0
    manifest = manifest_of(out)
    copy = by_name(manifest)["c_copy.mkv"]
    copy.update(status="done", rows=by_name(manifest)["a.mkv"]["rows"])
    del copy["duplicate_of"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    with np.load(shard_path(out, 0)) as shard:
        arrays = {key: shard[key] for key in shard.files}
    np.savez(shard_path(out, 2), **{**arrays, "episode": np.full_like(arrays["episode"], 2)})
    sides_seen = set()
    for seed in range(8):  # With 3 episodes and 2 held-out sides, a copy split apart is likely.
        split = tmp_path / f"split{seed}"
        result = cli(
            "split", "--data", out, "--val", "0.34", "--test", "0", "--tolerance", "0.5",
            "--seed", seed,
            "--out-dir", split,
        )  # fmt: skip
        assert result.code == 0, result.err
        assert "repeat the content" in result.err
        episodes = json.loads((split / "split.json").read_text())["episodes"]
        side_of = {e: name for name, ids in episodes.items() for e in ids}
        assert side_of[0] == side_of[2], episodes
        sides_seen.add(side_of[0])
    assert sides_seen == {"train", "val"}  # The pair does move, always together.


def test_a_rerun_verifies_every_shard_and_rebuilds_a_missing_or_damaged_one(
    cli, media, videos, tmp_path
):
    out = tmp_path / "DS"
    assert cli(*build_args(media, out, videos=videos)).code == 0
    intact = tree_bytes(out)
    result = cli(*build_args(media, out, videos=videos))
    assert result.code == 0, result.err
    assert "wrote" not in result.err and "checked" in result.err and "2 shards intact" in result.err
    assert tree_bytes(out) == intact

    shard_path(out, 1).unlink()
    flip_data_byte(shard_path(out, 0))
    result = cli(*build_args(media, out, videos=videos))
    assert result.code == 0, result.err
    assert "its shard is missing; building it again" in result.err
    assert "CRC" in result.err
    assert "2 missing or damaged shards built again" in result.err
    assert shard_path(out, 0).read_bytes() == intact[shard_path(out, 0)]
    assert shard_path(out, 1).read_bytes() == intact[shard_path(out, 1)]


def test_a_shard_with_another_row_count_is_rebuilt(cli, media, videos, tmp_path):
    out = tmp_path / "DS"
    assert cli(*build_args(media, out, videos=videos)).code == 0
    manifest = manifest_of(out)
    manifest["sources"][1]["rows"] += 1
    (out / "manifest.json").write_text(json.dumps(manifest))
    result = cli(*build_args(media, out, videos=videos))
    assert result.code == 0, result.err
    assert "rows, the manifest says" in result.err and "1 missing or damaged" in result.err
    assert manifest_of(out)["sources"][1]["rows"] == manifest["sources"][1]["rows"] - 1


def test_train_clip_refuses_a_shard_whose_bytes_fail_their_crc(cli, media, videos, tmp_path):
    out = tmp_path / "DS"
    assert cli(*build_args(media, out, videos=videos)).code == 0
    flip_data_byte(shard_path(out, 1), "video.npy")
    run = tmp_path / "run"
    result = cli(
        "train-clip", "--train", out, "--out", run, "--epochs", "1", "--batch-size", "8",
        *SMALL_NET,
    )  # fmt: skip
    assert_clean_failure(result, "00001.npz", "video.npy", "CRC")
    assert not run.exists()


def test_directories_and_broken_links_with_video_names_are_skipped(cli, media, videos, tmp_path):
    (videos / "folder.mp4").mkdir()
    (videos / "dangling.mp4").symlink_to(tmp_path / "nowhere.mp4")
    (videos / "loop.mp4").symlink_to(videos / "loop.mp4")
    out = tmp_path / "DS"
    result = cli(*build_args(media, out, videos=videos))
    assert result.code == 0, result.err
    assert "Traceback" not in result.err
    sources = by_name(manifest_of(out))
    assert sources["folder.mp4"]["reason"] == "a directory, not a video file"
    assert sources["dangling.mp4"]["reason"].startswith("a dangling symbolic link")
    assert sources["loop.mp4"]["reason"] == "a symbolic link loop"
    assert all(sources[n]["status"] == "skipped" for n in ("folder.mp4", "dangling.mp4"))
    assert sources["a.mkv"]["status"] == sources["b.mp4"]["status"] == "done"
    assert all(f"{name}: skipped" in result.err for name in ("folder.mp4", "loop.mp4"))


def test_a_build_without_a_window_leaves_no_ds_and_a_rerun_with_videos_works(cli, media, tmp_path):
    bad = tmp_path / "bad"
    write_video(bad / "short.mp4", 1.5)  # Under skip + 1 s.
    (bad / "junk.mp4").write_bytes(b"not a video")
    out = tmp_path / "DS"
    assert_clean_failure(cli(*build_args(media, out, videos=bad)), "no video gave a window")
    assert not out.exists()
    shutil.copy(media["videos"] / "cave" / "d.mp4", bad / "good.mp4")
    result = cli(*build_args(media, out, videos=bad))
    assert result.code == 0, result.err
    assert by_name(manifest_of(out))["good.mp4"]["status"] == "done"


def test_a_rerun_with_other_videos_says_what_changed_and_how_to_proceed(
    cli, media, videos, tmp_path
):
    out = tmp_path / "DS"
    assert cli(*build_args(media, out, videos=videos)).code == 0
    before = tree_bytes(out)
    write_video(videos / "new.mp4", 3.0, seed=9)
    result = cli(*build_args(media, out, videos=videos))
    assert_clean_failure(result, "other videos (new:", "new.mp4", "use a new --out, or delete")
    assert tree_bytes(out) == before


@pytest.mark.parametrize(
    "damage, fragment",
    [
        (lambda m: m["sources"][0].pop("hash"), "sources[0] has no 'hash' field"),
        (lambda m: m["sources"][1].update(rows="13"), "sources[1] 'rows' is str, not int"),
        (lambda m: m["sources"][0].update(status="finished"), "sources[0] has status"),
        (lambda m: m.pop("settings"), "'settings' field is missing"),
        (lambda m: m["sources"].append(7), "sources[3] is not an object"),
    ],
)
def test_a_damaged_manifest_is_one_line_for_every_reader(
    cli, media, videos, tmp_path, damage, fragment
):
    out = tmp_path / "DS"
    assert cli(*build_args(media, out, videos=videos)).code == 0
    manifest = manifest_of(out)
    damage(manifest)
    (out / "manifest.json").write_text(json.dumps(manifest))
    for command in (
        build_args(media, out, videos=videos),
        ["split", "--data", out, "--out-dir", tmp_path / "split"],
        ["train-clip", "--train", out, "--out", tmp_path / "run", "--batch-size", "8", *SMALL_NET],
    ):
        assert_clean_failure(cli(*command), "damaged manifest", fragment)


def test_a_resumed_build_counts_only_videos_built_as_done(cli, media, videos, tmp_path):
    """a.mkv done, b.mp4 pending (as a kill leaves it), c_copy.mkv a duplicate, and a
    directory named like a video, skipped: one is done, not three."""
    (videos / "d_folder.mp4").mkdir()
    out = tmp_path / "DS"
    assert cli(*build_args(media, out, videos=videos)).code == 0
    manifest = manifest_of(out)
    b = by_name(manifest)["b.mp4"]
    b["status"] = "pending"
    del b["rows"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    result = cli(*build_args(media, out, videos=videos))
    assert result.code == 0, result.err
    assert "build-dataset: 1 videos already done, 1 to go" in result.err


def test_a_manifest_from_before_held_frames_continues_only_under_the_old_rule(
    cli, media, videos, tmp_path
):
    out = tmp_path / "DS"
    assert cli(*build_args(media, out, videos=videos)).code == 0
    manifest = manifest_of(out)
    assert manifest["settings"]["held_frame_seconds"] == 0.25
    del manifest["settings"]["held_frame_seconds"]  # As written before the setting existed.
    (out / "manifest.json").write_text(json.dumps(manifest))
    assert_clean_failure(
        cli(*build_args(media, out, videos=videos)),
        "was built with other settings (held_frame_seconds is 0.0 there, 0.25 now)",
    )
    result = cli(*build_args(media, out, "--held-frame-seconds", "0", videos=videos))
    assert result.code == 0, result.err
    assert "all 2 shards intact" in result.err
