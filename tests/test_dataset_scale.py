"""build-dataset at scale: decode workers beside the encoder, a build split over processes and
merged, bf16 autocast on CPU. The oracle of each is the plain build: one process, decoding
and encoding in turn, float32."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.synthetic_video import write_video
from jaxclip.data.dataset_dir import load_dataset_dir, shard_path
from jaxclip.train.crash_hook import CRASH_ENV
from tests import test_dataset
from tests.conftest import assert_clean_failure
from tests.test_dataset import build_args

media = test_dataset.media
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def videos(media, tmp_path_factory):
    """Episodes 0-5 in name order: three distinct videos, a copy of episode 0 (in the other
    shard of two), one too short for a window and one that is not a video."""
    folder = tmp_path_factory.mktemp("scale_videos")
    shutil.copy(media["videos"] / "cave" / "b.mkv", folder / "a.mkv")
    shutil.copy(media["videos"] / "cave" / "d.mp4", folder / "b.mp4")
    shutil.copy(media["videos"] / "cave" / "c.mp4", folder / "c.mp4")
    shutil.copy(folder / "a.mkv", folder / "d_copy_of_a.mkv")
    write_video(folder / "e_short.mp4", 1.5, seed=4)
    (folder / "f_corrupt.mp4").write_bytes(os.urandom(4096))
    return folder


@pytest.fixture(scope="module")
def single(media, videos, tmp_path_factory):
    from experiments.main import main

    out = tmp_path_factory.mktemp("single") / "DS"
    argv = build_args(media, out, "--decode-workers", "0", videos=videos)
    assert main([str(a) for a in argv]) == 0
    return out


def assert_same_build(ours: Path, theirs: Path) -> None:
    """The same manifest, byte for byte, and every listed shard's arrays bitwise."""
    assert (ours / "manifest.json").read_text() == (theirs / "manifest.json").read_text()
    manifest = json.loads((theirs / "manifest.json").read_text())
    done = [s["episode"] for s in manifest["sources"] if s["status"] == "done"]
    assert done, manifest
    for episode in done:
        with np.load(shard_path(ours, episode)) as a, np.load(shard_path(theirs, episode)) as b:
            assert sorted(a.files) == sorted(b.files)
            for key in b.files:
                assert a[key].dtype == b[key].dtype and a[key].tobytes() == b[key].tobytes(), key


def test_the_single_build_lists_what_each_video_gave(single):
    statuses = {
        os.path.basename(s["path"]): s["status"]
        for s in json.loads((single / "manifest.json").read_text())["sources"]
    }
    assert statuses == {
        "a.mkv": "done", "b.mp4": "done", "c.mp4": "done", "d_copy_of_a.mkv": "duplicate",
        "e_short.mp4": "skipped", "f_corrupt.mp4": "skipped",
    }  # fmt: skip


def test_decode_workers_build_bitwise_what_one_process_builds(cli, media, videos, single, tmp_path):
    out = tmp_path / "DS"
    result = cli(*build_args(media, out, "--decode-workers", "2", videos=videos))
    assert result.code == 0, result.err
    assert_same_build(out, single)


def shard_command(media, videos, out, index, count=2):
    argv = build_args(media, out, "--num-shards", str(count), "--shard-index", str(index),
                      "--decode-workers", "0", videos=videos)  # fmt: skip
    return [sys.executable, "-m", "experiments.main", *map(str, argv)]


def run_at_once(commands, env_extra=None):
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", **(env_extra or {})}
    running = [
        subprocess.Popen(c, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True) for c in commands
    ]
    return [(process.wait(timeout=600), process.stderr.read()) for process in running]


@pytest.fixture(scope="module")
def sharded(media, videos, tmp_path_factory):
    """Two shard processes building into one DS/ at the same time, not yet merged."""
    out = tmp_path_factory.mktemp("sharded") / "DS"
    for code, err in run_at_once([shard_command(media, videos, out, i) for i in (0, 1)]):
        assert code == 0, err
    return out


def test_two_shards_built_at_once_then_merged_equal_one_process(cli, sharded, single, tmp_path):
    assert not (sharded / "manifest.json").exists()  # No shard writes the joined manifest.
    assert sorted(p.name for p in sharded.glob("manifest.*")) == [
        "manifest.shard-0-of-2.json", "manifest.shard-1-of-2.json",
    ]  # fmt: skip
    copy = tmp_path / "merged"
    result = cli("build-dataset", "--merge", sharded, "--out", copy)
    assert result.code == 0, result.err
    assert "d_copy_of_a.mkv: the same content as episode 0" in result.err
    assert_same_build(copy, single)
    in_place = cli("build-dataset", "--merge", sharded, "--out", sharded)
    assert in_place.code == 0, in_place.err
    assert_same_build(sharded, single)
    data = load_dataset_dir(copy)
    assert data["audio"].shape[0] == json.loads((single / "manifest.json").read_text())["rows"]


def test_a_killed_shard_resumes_and_the_merge_still_equals_one_process(
    media, videos, single, tmp_path, cli
):
    """Shard 0 of 2 (episodes 0, 2, 4) is killed once episode 2's shard file is written and
    before its manifest says so; its rerun builds episode 2 again and episode 4."""
    out = tmp_path / "DS"
    ((killed, err),) = run_at_once(
        [shard_command(media, videos, out, 0)], {CRASH_ENV: "shard-written:2"}
    )
    assert killed == -9, err
    sources = json.loads((out / "manifest.shard-0-of-2.json").read_text())["sources"]
    assert [s["status"] for s in sources] == ["done", "pending", "pending"]
    for index in (0, 1):
        code, err = run_at_once([shard_command(media, videos, out, index)])[0]
        assert code == 0, err
    result = cli("build-dataset", "--merge", out, "--out", out)
    assert result.code == 0, result.err
    assert_same_build(out, single)


def test_the_merge_refuses_an_incomplete_or_mixed_build(cli, media, videos, sharded, tmp_path):
    lone = tmp_path / "lone"
    lone.mkdir()
    shutil.copy(sharded / "manifest.shard-0-of-2.json", lone)
    assert_clean_failure(
        cli("build-dataset", "--merge", lone, "--out", tmp_path / "m1"), "shards 1 of 2 are missing"
    )
    unfinished = json.loads((sharded / "manifest.shard-1-of-2.json").read_text())
    unfinished["sources"][0]["status"] = "pending"
    (lone / "manifest.shard-1-of-2.json").write_text(json.dumps(unfinished))
    assert_clean_failure(
        cli("build-dataset", "--merge", lone, "--out", tmp_path / "m2"), "shard 1 is unfinished"
    )
    other = json.loads((sharded / "manifest.shard-1-of-2.json").read_text())
    other["settings"]["overlap"] = 0.5
    (lone / "manifest.shard-1-of-2.json").write_text(json.dumps(other))
    assert_clean_failure(
        cli("build-dataset", "--merge", lone, "--out", tmp_path / "m3"), "other settings"
    )
    assert not any((tmp_path / name).exists() for name in ("m1", "m2", "m3"))


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        (["--num-shards", "2", "--shard-index", "2"], "--shard-index 2 is not below"),
        (["--merge", "X"], "--merge joins finished shards; it takes no --videos"),
    ],
)
def test_bad_shard_options_are_one_line(cli, media, videos, tmp_path, extra, fragment):
    assert_clean_failure(cli(*build_args(media, tmp_path / "DS", *extra, videos=videos)), fragment)


def test_a_ds_of_unmerged_shards_says_to_merge(cli, sharded, tmp_path):
    unmerged = tmp_path / "DS"
    shutil.copytree(sharded, unmerged)
    (unmerged / "manifest.json").unlink(missing_ok=True)  # As before the merge.
    result = cli("split", "--data", unmerged, "--out-dir", tmp_path / "s")
    assert_clean_failure(
        result, "no manifest.json; join them with steve-audio build-dataset --merge"
    )


def test_bf16_autocast_on_cpu_rows_are_float32_and_close_to_float32(media, videos, single):
    """bf16 products keep ~3 significant digits: every row within a cosine of 0.99 of its
    float32 row, none identical (the products did run in bf16)."""
    import torch

    from policy_bridge.dataset.build import BuildSettings, video_rows
    from policy_bridge.dataset.window_encoder import EncoderCalls, WindowEncoder
    from policy_bridge.models.ast_model import load_ast
    from policy_bridge.models.mineclip_checkpoint import load_mineclip

    encoders = (load_mineclip(media["mineclip"]), load_ast(media["ast"]))
    settings = BuildSettings(skip_seconds=test_dataset.SKIP)
    rows = {}
    for autocast in (False, True):
        encoder = WindowEncoder(*encoders, autocast=autocast)
        assert encoder.precision == ("bfloat16" if autocast else "float32")
        rows[autocast], _ = video_rows(encoder, videos / "c.mp4", 2, None, settings, EncoderCalls())
    for key in ("audio", "video"):
        ours, theirs = rows[True][key], rows[False][key]
        assert ours.dtype == np.float32
        cosine = torch.nn.functional.cosine_similarity(
            torch.from_numpy(ours), torch.from_numpy(theirs)
        )
        assert cosine.min() > 0.99, (key, cosine.min())
        assert not np.array_equal(ours, theirs), key


def test_a_ds_built_in_float32_refuses_to_continue_in_bf16(cli, media, videos, single, tmp_path):
    out = tmp_path / "DS"
    shutil.copytree(single, out)
    result = cli(*build_args(media, out, "--autocast", "--device", "cpu", videos=videos))
    assert_clean_failure(result, "was built with other settings", "'encoder_precision': 'float32'")


def test_decode_workers_default_to_the_spare_cores_only_beside_a_gpu(monkeypatch):
    import jaxclip.parallel.devices
    from policy_bridge.dataset.decode import default_decode_workers

    monkeypatch.setattr(jaxclip.parallel.devices, "usable_cores", lambda: 16)
    assert default_decode_workers("cuda") == 15
    assert default_decode_workers("cuda:1") == 15
    assert default_decode_workers("cpu") == 0  # The CPU encoders use every core already.


@pytest.mark.parametrize("shard", [None, {"index": 2, "count": 2, "videos": 6}, {"index": "0"}])
def test_a_shard_manifest_without_a_valid_shard_record_is_one_line(cli, sharded, tmp_path, shard):
    lone = tmp_path / "lone"
    lone.mkdir()
    manifest = json.loads((sharded / "manifest.shard-0-of-2.json").read_text())
    manifest["shard"] = shard
    (lone / "manifest.shard-0-of-2.json").write_text(json.dumps(manifest))
    result = cli("build-dataset", "--merge", lone, "--out", tmp_path / "m")
    assert_clean_failure(result, "has no valid 'shard' record")
