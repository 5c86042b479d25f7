"""``build-dataset``: gameplay videos -> ``DS/`` of paired AST / MineCLIP window embeddings.

One shard per video (``jaxclip.data.dataset_dir`` reads them), written atomically, and a manifest
rewritten atomically after each video: the sources (size, content hash, status, rows and each
stream's clock, or why a video was skipped), the settings and the encoders' file hashes.
Videos with the same content are one source: the first is built, the copies are listed as
duplicates. Rerunning the same command on the same ``DS/`` continues: every finished shard
is checked (present, its CRCs, its row count) and a bad one is built again, skipped videos
stay skipped, the one a kill interrupted is redone. Other settings, encoders or videos are
refused, saying how to proceed (``policy_bridge.dataset.manifest`` decides).
"""

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from jaxclip import __version__
from jaxclip.crash_hook import crash_point
from jaxclip.data.dataset_dir import DONE, MANIFEST_FILE, SKIPPED, shard_path
from jaxclip.errors import UserInputError, option
from jaxclip.fileio import check_out_dir, save_npz_atomic, write_json_atomic
from jaxclip.progress import progress
from jaxclip.runlock import LOCK_FILE, lock_run_dir
from policy_bridge.dataset.decode import PreparedVideo, decoded_videos, prepare_video, video_frames
from policy_bridge.dataset.manifest import (
    Shard,
    nothing_to_build,
    pending_sources,
    remove_empty_build,
    start_manifest,
    update_totals,
    verify_finished,
)
from policy_bridge.dataset.sources import VideoList, source_entry, video_identity
from policy_bridge.dataset.window_encoder import EncoderCalls
from policy_bridge.media.timeline import HELD_FRAME_SECONDS, MediaError

# Held while a shard compares itself with the other shards of its DS/ and writes its first
# manifest, so that two shards of different builds starting at once cannot both begin.
BUILD_CHECK_LOCK = f"{LOCK_FILE}.build-check"


@dataclasses.dataclass(frozen=True)
class BuildSettings:
    """Everything that shapes the rows; a resumed build must use the same."""

    skip_seconds: float = 120.0  # The paper skips every video's first 2 minutes (intros).
    overlap: float = 0.75  # 1 s windows every 0.25 s.
    frame_sampling: str = "floor"  # Which 16 of a window's 32 timeline frames.
    resize: str = "linear"  # cv2's filter to 160x256: linear (MineCLIP's, STEVE-1's) or area.
    audio_stream: int = 0  # Which audio stream: recordings with a microphone track have two.
    # Gaps between video frames up to this long hold the frame before them; longer are holes.
    held_frame_seconds: float = HELD_FRAME_SECONDS
    task_from_folder: bool = False  # Label rows with the video's parent folder name.
    # What the encoders computed in: float32, or under --autocast bfloat16 (CPU) or float16
    # (CUDA). Rows of different precisions never share a DS/.
    encoder_precision: str = "float32"


def encode_rows(encoder, prepared: PreparedVideo, frames, episode: int, task, settings, calls):
    """The shard's arrays of one prepared video, its ``frames`` decoded here or by a worker."""
    starts = prepared.starts
    rows = {
        "audio": encoder.audio_logits(prepared.waveform, starts),
        "video": encoder.embed_frames(frames, starts, settings.frame_sampling, calls),
        "episode": np.full(starts.shape, episode, np.int32),
        "start_s": starts.astype(np.float32),
    }
    if task is not None:
        rows["task"] = np.array([task] * starts.size)
    return rows


def video_rows(encoder, path: Path, episode: int, task: str | None, settings, calls):
    """(the shard's arrays, the manifest's record of the streams) of one video, decoded and
    encoded in this process; MediaError when it cannot give a window."""
    prepared = prepare_video(path, settings)
    frames = video_frames(path, prepared, settings)
    return encode_rows(encoder, prepared, frames, episode, task, settings, calls), prepared.streams


@dataclasses.dataclass
class BuildReport:
    """What a run of ``build_dataset`` did, for its closing line."""

    manifest: dict
    built: int = 0  # Videos encoded by this run.
    rebuilt: list[str] = dataclasses.field(default_factory=list)  # Bad shards built again.
    checked: int = 0  # Finished shards verified intact.


def build_dataset(
    videos,
    encoder,
    out,
    settings: BuildSettings,
    encoders: dict,
    decode_workers: int = 0,
    shard: Shard | None = None,
) -> BuildReport:
    """Builds or continues ``out`` from ``videos`` (a VideoList, or paths in episode order).
    A build where no video gives a window leaves no ``out`` (a shard's build keeps its
    manifest: the merge decides). A shard refuses a DS/ that holds another build's shards
    before it writes anything."""
    out = check_out_dir(out, f"use a new {option('out')}")
    found = videos if isinstance(videos, VideoList) else VideoList(list(videos))
    paths = found.videos
    episodes = shard.episodes(len(paths)) if shard else list(range(len(paths)))
    sources = [source_entry(paths[episode], episode) for episode in episodes]
    manifest = {
        "tool": "steve-audio",
        "version": __version__,
        "settings": dataclasses.asdict(settings),
        "encoders": encoders,
        "sources": sources,
    }
    if found.skipped_folders:
        manifest["skipped_folders"] = found.skipped_folders
    if shard:
        video_list = [video_identity(path) for path in paths]
        manifest["shard"] = {
            "index": shard.index,
            "count": shard.count,
            "videos": len(paths),
            "video_list": video_list,
        }
        out.mkdir(parents=True, exist_ok=True)
        check = lock_run_dir(out, lock_file=BUILD_CHECK_LOCK, wait=True)
        try:
            manifest, resumed = start_manifest(out, manifest, episodes, shard)
            lock = lock_run_dir(out, lock_file=shard.lock_file)
            update_totals(manifest)
            write_json_atomic(out / shard.manifest_name, manifest)  # Seen by later shards.
        finally:
            check.release()
    else:
        manifest, resumed = start_manifest(out, manifest, episodes, None)
        out.mkdir(parents=True, exist_ok=True)
        lock = lock_run_dir(out)
    try:
        report = BuildReport(manifest)
        if resumed:
            report.rebuilt = verify_finished(manifest, out)
            report.checked = sum(s["status"] == DONE for s in manifest["sources"])
        name = shard.manifest_name if shard else MANIFEST_FILE
        if shard and not resumed and not pending_sources(manifest):
            print(f"build-dataset: {nothing_to_build(shard, manifest)}", file=sys.stderr)
        report.built = _build_pending(manifest, paths, encoder, out, settings, decode_workers, name)
    finally:
        lock.release()
    if not shard and not any(s["status"] == DONE for s in manifest["sources"]):
        remove_empty_build(out)
        raise UserInputError(
            f"{out}: no video gave a window (see the warnings above); nothing was kept"
        )
    return report


def _build_pending(
    manifest, videos, encoder, out: Path, settings: BuildSettings, decode_workers: int, name: str
) -> int:
    """Encodes the pending sources; returns how many gave rows."""
    pending = pending_sources(manifest)
    done = sum(s["status"] == DONE for s in manifest["sources"])
    if done and pending:
        print(f"build-dataset: {done} videos already done, {len(pending)} to go", file=sys.stderr)
    if not pending:
        return 0  # A finished build: nothing is rewritten.
    update_totals(manifest)
    write_json_atomic(out / name, manifest)
    windows, built, started = 0, 0, time.perf_counter()
    by_episode = {source["episode"]: source for source in pending}
    jobs = [(source["episode"], videos[source["episode"]]) for source in pending]
    bar = progress(total=len(jobs), desc="build-dataset", unit="video", file=sys.stderr)
    for episode, prepared, frames in decoded_videos(jobs, settings, decode_workers):
        source, path = by_episode[episode], videos[episode]
        task = path.parent.name if settings.task_from_folder else None
        calls = EncoderCalls()
        try:
            if isinstance(prepared, MediaError):
                raise prepared
            rows = encode_rows(encoder, prepared, frames, episode, task, settings, calls)
        except MediaError as error:
            source.update(status=SKIPPED, reason=str(error))
            tqdm.write(f"warning: {path}: skipped: {error}", file=sys.stderr)
        else:
            save_npz_atomic(shard_path(out, episode), rows)
            crash_point("shard-written", episode)
            windows += rows["audio"].shape[0]
            built += 1
            source.update(
                status=DONE,
                rows=int(rows["audio"].shape[0]),
                frames_encoded=calls.frames,
                **prepared.streams,
            )
            rotation = prepared.streams["video"]["rotation"]
            if rotation:
                tqdm.write(
                    f"warning: {path}: its display matrix turns the picture {rotation} degrees; "
                    "its frames are used as stored, unrotated (re-encode it with ffmpeg, which "
                    "applies the rotation, to train on what a player shows)",
                    file=sys.stderr,
                )
        update_totals(manifest)
        write_json_atomic(out / name, manifest)
        rate = windows / max(time.perf_counter() - started, 1e-9)
        bar.set_postfix({"windows": windows, "windows/s": f"{rate:.1f}"}, refresh=False)
        bar.update(1)
    bar.close()
    return built
