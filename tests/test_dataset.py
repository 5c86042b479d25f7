"""build-dataset, split and visual goals on short synthetic videos written with PyAV (MPEG-4
video at 30 fps, AAC or PCM stereo audio at 44.1 kHz), with small random-init encoders in the
official layouts."""

import json
import shutil

import numpy as np
import pytest
import torch

from experiments.synthetic_video import decode_index, write_video
from jaxclip.data.dataset_dir import load_dataset_dir, shard_path
from policy_bridge.dataset.window_encoder import EncoderCalls, WindowEncoder
from policy_bridge.media.video import timeline_frames
from policy_bridge.media.windows import frame_offsets, window_starts
from policy_bridge.models.mineclip_checkpoint import load_mineclip
from tests.conftest import SMALL_NET, assert_clean_failure

SKIP = 1.0  # Seconds skipped per video in these tests (the default is the paper's 120).


@pytest.fixture(scope="module")
def media(tmp_path_factory):
    from experiments.main import main

    root = tmp_path_factory.mktemp("media")
    assert main(["encoders", "random", "--out", str(root / "enc"), "--seed", "1"]) == 0
    videos = root / "videos"
    write_video(videos / "forest" / "a.mp4", 4.0, seed=0)  # AAC audio.
    write_video(videos / "cave" / "b.mkv", 3.0, audio_codec="pcm_s16le", seed=1)
    write_video(videos / "cave" / "c.mp4", 5.0, seed=2)
    write_video(videos / "cave" / "d.mp4", 3.5, seed=3)
    return {
        "root": root,
        "videos": videos,
        "mineclip": root / "enc" / "mineclip_attn.pth",
        "ast": root / "enc" / "ast",
    }


def build_args(media, out, *extra, videos=None):
    return [
        "build-dataset",
        "--videos",
        videos or media["videos"],
        "--mineclip",
        media["mineclip"],
        "--ast",
        media["ast"],
        "--out",
        out,
        "--skip-seconds",
        str(SKIP),
        *extra,
    ]


@pytest.fixture(scope="module")
def built(media):
    from experiments.main import main

    out = media["root"] / "DS"
    assert main([str(a) for a in build_args(media, out, "--task-from-folder")]) == 0
    return out


def test_windows_follow_hand_arithmetic(built):
    data = load_dataset_dir(built)
    # Episodes in sorted path order: cave/b (3 s), cave/c (5 s), cave/d (3.5 s), forest/a (4 s).
    # Windows: floor((D - skip - 1) / 0.25) + 1.
    expected = {0: 5, 1: 13, 2: 7, 3: 9}
    counts = {int(e): int((data["episode"] == e).sum()) for e in np.unique(data["episode"])}
    assert counts == expected
    starts = data["start_s"][data["episode"] == 1]
    np.testing.assert_allclose(starts, 1.0 + 0.25 * np.arange(13))
    assert data["audio"].shape == (34, 527) and data["video"].shape == (34, 512)
    assert set(data["task"].tolist()) == {"cave", "forest"}
    assert np.isfinite(data["audio"]).all() and np.isfinite(data["video"]).all()
    manifest = json.loads((built / "manifest.json").read_text())
    assert manifest["rows"] == 34 and len(manifest["sources"]) == 4
    assert all(s["status"] == "done" and len(s["hash"]) == 32 for s in manifest["sources"])


def test_window_starts_by_hand():
    np.testing.assert_allclose(
        window_starts(123.0, 120.0, 0.75),
        [120, 120.25, 120.5, 120.75, 121, 121.25, 121.5, 121.75, 122],
    )
    assert window_starts(120.9, 120.0, 0.75).size == 0
    # A stream that starts at 120.6 s: the grid stays on 120 + k/4.
    np.testing.assert_allclose(
        window_starts(123.0, 120.0, 0.75, 120.6), [120.75, 121, 121.25, 121.5, 121.75, 122]
    )


def test_the_32_fps_timeline_takes_the_latest_frame_at_or_before_each_tick(media):
    path = media["videos"] / "cave" / "c.mp4"  # 30 fps.
    ticks = list(range(0, 96))
    for tick, frame in timeline_frames(path, ticks):
        assert frame.shape == (160, 256, 3) and frame.dtype == np.uint8
        assert decode_index(frame) == (tick * 30) // 32, tick  # floor: at or before g/32 s.


# 17 windows of a 5 s video, starting on ticks 0, 8, ..., 128. By hand: floor uses the even
# ticks 0-156 (79) and each window's tick 31, 31 + 8k for k = 0..16 (17): 96; stride uses the
# even ticks 0-158 (80). The long-video limits, 5 and 4 per window, are in the benchmark.
@pytest.mark.parametrize("sampling, frames", [("floor", 96), ("stride", 80)])
def test_the_frame_cache_equals_the_naive_path_with_fewer_encoder_calls(media, sampling, frames):
    from policy_bridge.models.ast_model import load_ast

    encoder = WindowEncoder(load_mineclip(media["mineclip"]), load_ast(media["ast"]))
    path, starts = media["videos"] / "cave" / "c.mp4", window_starts(5.0, 0.0, 0.75)
    cached_calls, naive_calls = EncoderCalls(), EncoderCalls()
    cached = encoder.video_embeddings(path, starts, sampling, cached_calls)
    naive = encoder.video_embeddings(path, starts, sampling, naive_calls, cache=False)
    assert np.linalg.norm(cached - naive) / np.linalg.norm(naive) <= 1e-5
    assert naive_calls.per_window() == 16
    assert cached_calls.frames == frames and cached_calls.windows == 17


def test_an_original_avclip_gives_both_encoders(cli, media, built, tmp_path):
    attn = torch.load(media["mineclip"], weights_only=True)["state_dict"]
    full = {
        "vision_encoder." + k.removeprefix("model.clip_model.vision_model."): v
        for k, v in attn.items()
        if k.startswith("model.clip_model.vision_model.")
    }
    full.update(
        {
            k.removeprefix("model."): v
            for k, v in attn.items()
            if k.startswith("model.temporal_encoder.")
        }
    )
    from transformers import ASTForAudioClassification

    from tests.ast_fixtures import to_original_layout

    ast = ASTForAudioClassification.from_pretrained(media["ast"])
    full.update(
        {
            "audio_encoder." + k.removeprefix("module."): v
            for k, v in to_original_layout(ast).items()
        }
    )
    full["logit_scale"] = torch.tensor(2.0)
    torch.save({"state_dict": full}, tmp_path / "avclip.pth")
    single = tmp_path / "videos"
    shutil.copytree(media["videos"] / "forest", single / "forest")
    out = tmp_path / "DS"
    result = cli(
        "build-dataset",
        "--videos",
        single,
        "--encoders",
        tmp_path / "avclip.pth",
        "--out",
        out,
        "--skip-seconds",
        str(SKIP),
    )
    assert result.code == 0, result.err
    ours, reference = load_dataset_dir(out), load_dataset_dir(built)
    rows = reference["episode"] == 3  # forest/a.mp4 in the full build.
    np.testing.assert_allclose(ours["video"], reference["video"][rows], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ours["audio"], reference["audio"][rows], rtol=1e-4, atol=1e-4)


def test_resume_redoes_only_the_interrupted_video(cli, media, monkeypatch, tmp_path):
    import policy_bridge.dataset.build as build

    out = tmp_path / "DS"
    real, seen = build.encode_rows, []

    def interrupt_on_third(encoder, prepared, frames, episode, *rest):
        seen.append(episode)
        if len(seen) == 3:
            raise KeyboardInterrupt
        return real(encoder, prepared, frames, episode, *rest)

    here = ["--decode-workers", "0"]  # The patched encoder runs in this process.
    monkeypatch.setattr(build, "encode_rows", interrupt_on_third)
    assert cli(*build_args(media, out, *here)).code == 130
    first_shard = shard_path(out, 0).read_bytes()
    monkeypatch.setattr(build, "encode_rows", lambda *a: (seen.append(a[3]), real(*a))[1])
    seen.clear()
    assert cli(*build_args(media, out, *here)).code == 0
    assert seen == [2, 3]  # cave/d.mp4 and forest/a.mp4; episodes 0 and 1 were finished.
    assert shard_path(out, 0).read_bytes() == first_shard
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    seen.clear()
    assert cli(*build_args(media, out, *here)).code == 0 and seen == []  # Finished: no change.
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    result = cli(*build_args(media, out, "--frame-sampling", "stride"))
    assert_clean_failure(result, "other settings")
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_bad_videos_are_listed_and_skipped_the_rest_is_built(cli, media, tmp_path):
    videos = tmp_path / "videos"
    write_video(videos / "silent.mp4", 3.0, audio_codec=None)
    write_video(videos / "short.mp4", 1.5)
    write_video(videos / "early_audio.mp4", 4.0, audio_seconds=2.5)  # Audio ends at 2.5 s.
    (videos / "corrupt.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"garbage" * 100)
    shutil.copy(media["videos"] / "cave" / "c.mp4", videos / "good.mp4")
    out = tmp_path / "DS"
    args = build_args(media, out, videos=videos)
    result = cli(*args)
    assert result.code == 0, result.err
    manifest = json.loads((out / "manifest.json").read_text())
    by_name = {s["path"].rsplit("/", 1)[1]: s for s in manifest["sources"]}
    assert by_name["silent.mp4"]["reason"] == "no audio stream"
    assert "too short" in by_name["short.mp4"]["reason"]
    assert "unreadable or corrupt" in by_name["corrupt.mp4"]["reason"]
    assert by_name["early_audio.mp4"]["rows"] == 3  # floor((2.5 - 1 - 1) / 0.25) + 1.
    assert by_name["good.mp4"]["rows"] == 13
    for name in ("silent.mp4", "short.mp4", "corrupt.mp4"):
        assert not shard_path(out, by_name[name]["episode"]).exists()
    listing = tmp_path / "list.txt"
    listing.write_text(f"{videos / 'good.mp4'}\n{videos / 'missing.mp4'}\n")
    result = cli(*build_args(media, tmp_path / "DS2", videos=listing))
    assert_clean_failure(result, "line 2 names a missing file")
    assert not (tmp_path / "DS2").exists()


def test_split_keeps_each_episode_on_one_side_and_training_reads_ds(cli, built, tmp_path):
    out = tmp_path / "splits"
    result = cli(
        "split", "--data", built, "--val", "0.25", "--test", "0.25", "--tolerance", "0.2",
        "--out-dir", out,
    )  # fmt: skip
    assert result.code == 0, result.err
    sides = {name: np.load(out / f"{name}.npz") for name in ("train", "val", "test")}
    episodes = {name: set(data["episode"].tolist()) for name, data in sides.items()}
    assert not (episodes["train"] & episodes["val"]) and not (episodes["train"] & episodes["test"])
    assert not (episodes["val"] & episodes["test"])
    assert sum(len(e) for e in episodes.values()) == 4
    assert all({"start_s", "task", "episode"} <= set(data.files) for data in sides.values())
    record = json.loads((out / "split.json").read_text())
    assert sorted(sum(record["episodes"].values(), [])) == [0, 1, 2, 3]
    run = tmp_path / "clip"
    result = cli(
        "train-clip",
        "--train",
        built,
        "--out",
        run,
        "--epochs",
        "1",
        "--batch-size",
        "16",
        *SMALL_NET,
    )
    assert result.code == 0, result.err
    assert cli("eval-clip", "--run", run, "--data", built).code == 0
    assert cli("prior-data", "--clip", run, "--data", built, "--out", tmp_path / "p.npz").code == 0


def test_goal_from_a_video_clip(cli, media, tmp_path):
    out = tmp_path / "goals.npz"
    clip = media["videos"] / "cave" / "b.mkv"
    result = cli("goal", "--video", clip, "--mineclip", media["mineclip"], "--out", out)
    assert result.code == 0, result.err
    encoder = load_mineclip(media["mineclip"])
    frames = [f for _, f in timeline_frames(clip, frame_offsets("floor").tolist())]
    with torch.no_grad():
        expected = encoder.encode_video(torch.from_numpy(np.stack(frames))[None]).numpy()
    with np.load(out) as goals:
        np.testing.assert_allclose(goals["goal"], expected, rtol=1e-5, atol=1e-6)
        assert goals["modality"].tolist() == ["visual"] and goals["task"].tolist() == ["cave"]
    assert_clean_failure(cli("goal", "--video", clip, "--out", out), "--mineclip")


def test_a_ds_built_before_the_one_clock_is_refused(cli, media, built, tmp_path):
    old = tmp_path / "DS"
    shutil.copytree(built, old)
    manifest = json.loads((old / "manifest.json").read_text())
    # The settings record of builds that rounded the frame sampling and had one audio path.
    manifest["settings"] = {
        "skip_seconds": SKIP,
        "overlap": 0.75,
        "frame_sampling": "linspace",
        "task_from_folder": True,
    }
    (old / "manifest.json").write_text(json.dumps(manifest))
    before = {p: p.read_bytes() for p in old.rglob("*") if p.is_file()}
    result = cli(*build_args(media, old, "--task-from-folder"))
    assert_clean_failure(result, "other settings", "use a new --out")
    assert {p: p.read_bytes() for p in old.rglob("*") if p.is_file()} == before
