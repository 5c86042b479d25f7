"""build-dataset at scale: decode workers beside the encoder, a build split over processes and
merged, bf16 autocast on CPU. The oracle of each is the plain build: one process, decoding
and encoding in turn, float32."""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.synthetic_video import write_video
from jaxclip.crash_hook import CRASH_ENV
from jaxclip.data.dataset_dir import load_dataset_dir, shard_path
from tests import test_dataset
from tests.conftest import assert_clean_failure
from tests.test_dataset import build_args
from tests.test_dataset_reliability import flip_data_byte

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
    result = cli("merge-dataset", sharded, "--out", copy)
    assert result.code == 0, result.err
    assert "d_copy_of_a.mkv: the same content as episode 0" in result.err
    assert "old spelling" not in result.err
    assert_same_build(copy, single)
    # The old spelling merges the same, and says once that it is the old one.
    in_place = cli("build-dataset", "--merge", sharded, "--out", sharded)
    assert in_place.code == 0, in_place.err
    assert (
        in_place.err.count(
            "note: build-dataset --merge is the old spelling of steve-audio merge-dataset DS... "
            "--out DS"
        )
        == 1
    )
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
        cli("build-dataset", "--merge", lone, "--out", tmp_path / "m3"),
        "another build",
        "(settings: overlap is 0.5 here, 0.75 in shard 0)",
    )
    assert not any((tmp_path / name).exists() for name in ("m1", "m2", "m3"))


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        (["--num-shards", "2", "--shard-index", "2"], "--shard-index 2 is not below"),
        (["--merge", "X"], "merge-dataset: unrecognized arguments: --videos"),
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
        result, f"no manifest.json; join them with steve-audio merge-dataset {unmerged} --out"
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
    assert_clean_failure(
        result, "other settings (encoder_precision is 'float32' there, 'bfloat16' now)"
    )


@pytest.mark.parametrize("shard", [None, {"index": 2, "count": 2, "videos": 6}, {"index": "0"}])
def test_a_shard_manifest_without_a_valid_shard_record_is_one_line(cli, sharded, tmp_path, shard):
    lone = tmp_path / "lone"
    lone.mkdir()
    manifest = json.loads((sharded / "manifest.shard-0-of-2.json").read_text())
    manifest["shard"] = shard
    (lone / "manifest.shard-0-of-2.json").write_text(json.dumps(manifest))
    result = cli("build-dataset", "--merge", lone, "--out", tmp_path / "m")
    assert_clean_failure(result, "has no valid 'shard' record")


def tree_bytes(folder: Path) -> dict:
    """Every file's bytes but the locks' (they hold the last holder's pid)."""
    return {
        p.relative_to(folder): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and not p.name.startswith(".lock")
    }


def shard_args(media, out, index, count, *extra, videos):
    return build_args(media, out, "--num-shards", count, "--shard-index", index, *extra,
                      videos=videos)  # fmt: skip


@pytest.fixture(scope="module")
def other_encoders(tmp_path_factory):
    from experiments.main import main

    root = tmp_path_factory.mktemp("other_encoders")
    assert main(["encoders", "random", "--out", str(root), "--seed", "2"]) == 0
    return {"mineclip": root / "mineclip_attn.pth", "ast": root / "ast"}


def test_a_shard_of_another_build_is_refused_before_it_writes(
    cli, media, videos, single, sharded, other_encoders, tmp_path
):
    """Shard 0 of 2 is in the DS/; shard 1 of another build would overwrite its files."""
    out = tmp_path / "DS"
    shutil.copytree(sharded, out)  # Perhaps merged in place already: one manifest.json more.
    (out / "manifest.shard-1-of-2.json").unlink()
    before = tree_bytes(out)
    replaced = tmp_path / "replaced"
    shutil.copytree(videos, replaced)
    shutil.copy(videos / "a.mkv", replaced / "b.mp4")  # Another content under b's name.
    cases = [
        (shard_args(media, out, 0, 3, videos=videos), "(2 shards there, 3 now)"),
        (
            shard_args(media, out, 1, 2, "--overlap", "0.5", videos=videos),
            "(settings: overlap is 0.75 there, 0.5 now)",
        ),
        (
            shard_args({**media, **other_encoders}, out, 1, 2, videos=videos),
            "(encoders: ast.hash is",
        ),
        (
            shard_args(media, out, 1, 2, videos=replaced),
            f"(videos: episode 0 is {videos / 'a.mkv'} there, {replaced / 'a.mkv'} now)",
        ),
    ]
    for argv, detail in cases:
        result = cli(*argv)
        assert_clean_failure(
            result, f"{out}: holds manifest.shard-0-of-2.json, a shard of another build", detail
        )
        assert tree_bytes(out) == before, argv  # Not one file of the other build written.
    # A shard into a one-process build's DS/ is refused too: its files are another build's.
    assert_clean_failure(
        cli(*shard_args(media, single_copy(single, tmp_path), 1, 2, videos=videos)),
        "exists, is not empty and holds no build manifest",
    )
    # The same build's shard 1 still builds beside it, and the merge equals one process.
    assert cli(*shard_args(media, out, 1, 2, videos=videos)).code == 0
    assert cli("build-dataset", "--merge", out, "--out", out).code == 0
    assert_same_build(out, single)


def single_copy(single: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "single_copy"
    shutil.copytree(single, copy)
    return copy


def test_the_merge_compares_the_video_lists_themselves(cli, media, videos, tmp_path):
    """Shards of two lists of the same count, built apart; and a file replaced between the
    launches of two shards: each merge is refused naming the first path that differs."""
    renamed = tmp_path / "renamed"
    shutil.copytree(videos, renamed)
    first, second = tmp_path / "A", tmp_path / "B"
    assert cli(*shard_args(media, first, 0, 2, videos=videos)).code == 0
    assert cli(*shard_args(media, second, 1, 2, videos=renamed)).code == 0
    result = cli("build-dataset", "--merge", first, second, "--out", tmp_path / "m1")
    assert_clean_failure(
        result,
        f"{second / 'manifest.shard-1-of-2.json'}: belongs to another build",
        f"(videos: episode 0 is {renamed / 'a.mkv'} here, {videos / 'a.mkv'} in shard 0)",
    )
    # b.mp4 (episode 1, shard 1's) is replaced by another video between the two launches.
    moving = tmp_path / "moving"
    shutil.copytree(videos, moving)
    before, after = tmp_path / "before", tmp_path / "after"
    assert cli(*shard_args(media, before, 0, 2, videos=moving)).code == 0
    size = (moving / "b.mp4").stat().st_size
    write_video(moving / "b.mp4", 4.0, seed=9)
    assert cli(*shard_args(media, after, 1, 2, videos=moving)).code == 0
    result = cli("build-dataset", "--merge", before, after, "--out", tmp_path / "m2")
    new_size = (moving / "b.mp4").stat().st_size
    assert_clean_failure(
        result, f"(videos: {moving / 'b.mp4'} has size {new_size} here, {size} in shard 0)"
    )
    assert not any((tmp_path / name).exists() for name in ("m1", "m2"))


def test_a_shard_list_that_disagrees_with_its_own_entries_is_damaged(cli, sharded, tmp_path):
    lone = tmp_path / "lone"
    shutil.copytree(sharded, lone)
    name = "manifest.shard-1-of-2.json"
    manifest = json.loads((lone / name).read_text())
    manifest["shard"]["video_list"][1][0] = "/elsewhere/b.mp4"
    (lone / name).write_text(json.dumps(manifest))
    result = cli("build-dataset", "--merge", lone, "--out", tmp_path / "m")
    assert_clean_failure(result, f"{lone / name}: damaged manifest: episode 1 is", "/elsewhere/b")
    del manifest["shard"]["video_list"]
    (lone / name).write_text(json.dumps(manifest))
    result = cli("build-dataset", "--merge", lone, "--out", tmp_path / "m")
    assert_clean_failure(result, "records no video list", "rerun its build-dataset command")


def rewrite_shard(path: Path, **changes) -> None:
    """The shard with some arrays replaced: a valid npz, CRCs and all."""
    with np.load(path) as shard:
        arrays = {key: shard[key] for key in shard.files}
    np.savez(path, **{**arrays, **changes})


def test_the_merge_checks_every_shard_file_and_the_rerun_rebuilds_a_short_array(
    cli, media, videos, sharded, single, tmp_path
):
    """Episode 2 is the last finished video (of shard 0); episode 1 the last of shard 1."""
    out = tmp_path / "DS"
    shutil.copytree(sharded, out)
    manifest = json.loads((single / "manifest.json").read_text())
    last = manifest["sources"][2]
    assert last["status"] == "done" and last == max(
        (s for s in manifest["sources"] if s["status"] == "done"), key=lambda s: s["episode"]
    )
    flip_data_byte(shard_path(out, 2))
    result = cli("build-dataset", "--merge", out, "--out", tmp_path / "m1")
    assert_clean_failure(result, f"{last['path']}: ", "rerun the shard that built it")
    shutil.copy(shard_path(single, 2), shard_path(out, 2))
    with np.load(shard_path(out, 1)) as shard:
        short = shard["start_s"][:-1]
    rewrite_shard(shard_path(out, 1), start_s=short)
    result = cli("build-dataset", "--merge", out, "--out", tmp_path / "m2")
    assert_clean_failure(result, "its arrays disagree in length", f"start_s {short.size}")
    rerun = cli(*shard_args(media, out, 1, 2, "--decode-workers", "0", videos=videos))
    assert rerun.code == 0, rerun.err
    assert "its arrays disagree in length" in rerun.err and "building it again" in rerun.err
    assert cli("build-dataset", "--merge", out, "--out", out).code == 0
    assert_same_build(out, single)


def test_empty_shards_write_their_manifest_and_the_merge_equals_one_process(cli, media, tmp_path):
    """Four shards for three entries: shard 2 owns only a directory named like a video (a
    skip at collection), shard 3 owns nothing."""
    folder = tmp_path / "videos"
    folder.mkdir()
    shutil.copy(media["videos"] / "cave" / "b.mkv", folder / "a.mkv")
    shutil.copy(media["videos"] / "cave" / "d.mp4", folder / "b.mp4")
    (folder / "c_folder.mp4").mkdir()
    single = tmp_path / "single"
    assert cli(*build_args(media, single, "--decode-workers", "0", videos=folder)).code == 0
    out = tmp_path / "DS"
    said = {}
    for index in range(4):
        result = cli(*shard_args(media, out, index, 4, "--decode-workers", "0", videos=folder))
        assert result.code == 0, result.err
        said[index] = result.err
    assert "shard 2 of 4: no videos to build (its 1 were skipped" in said[2]
    assert "shard 3 of 4: no videos to build (4 shards for 3 videos)" in said[3]
    assert not any("no videos to build" in said[index] for index in (0, 1))
    empty = json.loads((out / "manifest.shard-3-of-4.json").read_text())
    assert empty["sources"] == [] and empty["rows"] == 0
    again = cli(*shard_args(media, out, 3, 4, videos=folder))  # A rerun: still fine.
    assert again.code == 0, again.err
    assert cli("build-dataset", "--merge", out, "--out", tmp_path / "merged").code == 0
    assert_same_build(tmp_path / "merged", single)


def test_videos_in_linked_folders_are_found_and_a_loop_is_listed_once(cli, media, tmp_path):
    root, disk = tmp_path / "videos", tmp_path / "disk"
    root.mkdir()
    (disk / "deep").mkdir(parents=True)
    shutil.copy(media["videos"] / "cave" / "b.mkv", root / "a.mkv")
    shutil.copy(media["videos"] / "cave" / "d.mp4", disk / "deep" / "b.mp4")
    os.symlink(disk, root / "disk")
    os.symlink(root, disk / "deep" / "up")
    out = tmp_path / "DS"
    result = cli(*build_args(media, out, videos=root))
    assert result.code == 0, result.err
    manifest = json.loads((out / "manifest.json").read_text())
    assert [(s["path"], s["status"]) for s in manifest["sources"]] == [
        (str(root / "a.mkv"), "done"),
        (str(disk / "deep" / "b.mp4"), "done"),  # Found through the link, named by its file.
    ]
    loop = root / "disk" / "deep" / "up"
    assert manifest["skipped_folders"] == [
        {"path": str(loop), "reason": f"a link back to {root}, a folder it is inside (a loop)"}
    ]
    assert result.err.count("not searched") == 1 and f"warning: {loop}: not searched" in result.err


def marked_processes(mark: str) -> dict[int, str]:
    """{pid: command line} of the live processes whose environment holds ``mark``."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            environ = (entry / "environ").read_bytes()
            status = (entry / "status").read_text()
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if mark.encode() in environ.split(b"\0") and "State:\tZ" not in status:
            found[int(entry.name)] = command
    return found


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs Linux's /proc")
def test_decode_workers_exit_when_the_build_is_killed(media, tmp_path):
    """The build is SIGKILLed once episode 0's shard is written, while each worker is blocked
    on a full queue (its long video needs more messages than the queue holds)."""
    import time

    folder = tmp_path / "videos"
    folder.mkdir()
    shutil.copy(media["videos"] / "cave" / "b.mkv", folder / "a.mkv")
    for name in ("b_long.mkv", "c_long.mkv"):
        write_video(folder / name, 40.0, size=(48, 80), audio_codec="pcm_s16le", seed=5)
    mark = f"STEVE_AUDIO_TEST_MARK={os.getpid()}-{tmp_path.name}"
    argv = build_args(media, tmp_path / "DS", "--decode-workers", "2", videos=folder)
    env = {**os.environ, CRASH_ENV: "shard-written:0", mark.split("=")[0]: mark.split("=")[1]}
    build = subprocess.Popen(
        [sys.executable, "-m", "experiments.main", *map(str, argv)],
        cwd=ROOT,
        env=env,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen = {}
    while build.poll() is None:
        seen |= {pid: cmd for pid, cmd in marked_processes(mark).items() if pid != build.pid}
        time.sleep(0.05)
    assert build.returncode == -9, build.stderr.read()
    workers = [pid for pid, command in seen.items() if "spawn_main" in command]
    assert len(workers) == 2, seen
    deadline = time.monotonic() + 10
    while marked_processes(mark) and time.monotonic() < deadline:
        time.sleep(0.1)
    orphans = marked_processes(mark)
    for pid in orphans:  # Not left behind by a failing run.
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    assert orphans == {}  # Workers and the resource tracker alike.


def test_a_stalled_encoder_leaves_each_worker_queue_bounded(media):
    """One worker, three 5 s videos: 4 messages each (prepared, 2 of 64 frames, end), 12 in
    all, against a queue of QUEUE_MESSAGES; nothing is read until the queue has filled."""
    import time

    from policy_bridge.dataset.build import BuildSettings
    from policy_bridge.dataset.decode import QUEUE_MESSAGES, start_workers

    jobs = [(episode, media["videos"] / "cave" / "c.mp4") for episode in range(3)]
    (queue,), (worker,) = start_workers(jobs, BuildSettings(skip_seconds=test_dataset.SKIP), 1)
    try:
        deadline = time.monotonic() + 120
        while queue.qsize() < QUEUE_MESSAGES and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)  # Time to overfill, were it unbounded.
        assert queue.qsize() == QUEUE_MESSAGES == 8 and worker.is_alive()
        kinds = [queue.get(timeout=60)[0] for _ in range(12)]
        assert kinds == ["prepared", "frames", "frames", "end"] * 3
        worker.join(timeout=30)
        assert worker.exitcode == 0
    finally:
        worker.terminate()
        worker.join()


@pytest.mark.parametrize(
    "extra",
    [
        ["--overlap", "0.75"],  # Even at its default: the merge reads the built settings.
        ["--shard-index", "0"],
        ["--num-shards", "1"],
        ["--resize", "linear"],
        ["--held-frame-seconds", "0.25"],
        ["--skip-seconds", "120"],
        ["--device", "cpu"],
        ["--batch-size", "64"],
        ["--decode-workers", "0"],
        ["--task-from-folder"],
    ],
)
def test_the_merge_refuses_options_only_a_build_reads(cli, sharded, tmp_path, extra):
    result = cli("build-dataset", "--merge", sharded, "--out", tmp_path / "m", *extra)
    assert_clean_failure(
        result, f"error: steve-audio merge-dataset: unrecognized arguments: {' '.join(extra)}"
    )
    assert not (tmp_path / "m").exists()


def test_the_merge_refuses_an_out_holding_files_it_does_not_write(cli, sharded, tmp_path):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "results.csv").write_text("mine")
    result = cli("build-dataset", "--merge", sharded, "--out", out)
    assert_clean_failure(result, f"{out}: is not empty", "(such as results.csv)")
    assert sorted(p.name for p in out.iterdir()) == ["results.csv"]
    (out / "results.csv").unlink()
    (out / "shards").mkdir()
    (out / "shards" / "notes.txt").write_text("mine")
    assert_clean_failure(cli("build-dataset", "--merge", sharded, "--out", out), "shards/notes.txt")


def test_a_shard_manifest_from_before_video_lists_records_its_list_on_a_rerun(
    cli, media, videos, sharded, single, tmp_path
):
    out = tmp_path / "DS"
    shutil.copytree(sharded, out)
    (out / "manifest.json").unlink(missing_ok=True)
    name = out / "manifest.shard-0-of-2.json"
    manifest = json.loads(name.read_text())
    expected = manifest["shard"].pop("video_list")
    name.write_text(json.dumps(manifest))  # As the previous release wrote it.
    assert_clean_failure(
        cli("build-dataset", "--merge", out, "--out", out), "records no video list"
    )
    rerun = cli(*shard_args(media, out, 0, 2, "--decode-workers", "0", videos=videos))
    assert rerun.code == 0, rerun.err
    assert json.loads(name.read_text())["shard"]["video_list"] == expected
    assert cli("build-dataset", "--merge", out, "--out", out).code == 0
    assert_same_build(out, single)
