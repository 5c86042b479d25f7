"""``build-dataset``: gameplay videos -> ``DS/`` of paired AST / MineCLIP window embeddings.

One shard per video (``jaxclip.data.dataset_dir`` reads them), written atomically, and a manifest
rewritten atomically after each video: the sources (size, content hash, status, rows and each
stream's clock, or why a video was skipped), the settings and the encoders' file hashes.
Videos with the same content are one source: the first is built, the copies are listed as
duplicates. Rerunning the same command on the same ``DS/`` continues: every finished shard
is checked (present, its CRCs, its row count) and a bad one is built again, skipped videos
stay skipped, the one a kill interrupted is redone. Other settings, encoders or videos are
refused, saying how to proceed.
"""

import contextlib
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from jaxclip import __version__
from jaxclip.data.dataset_dir import (
    DONE,
    MANIFEST_FILE,
    PENDING,
    SHARD_MANIFEST_GLOB,
    SHARDS_DIR,
    SKIPPED,
    read_manifest,
    shard_manifest_name,
    shard_path,
    shard_problem,
)
from jaxclip.errors import UserInputError
from jaxclip.fileio import read_json, save_npz_atomic, write_json_atomic
from jaxclip.progress import progress
from jaxclip.runlock import LOCK_FILE, lock_run_dir
from jaxclip.train.crash_hook import crash_point
from policy_bridge.dataset.build_identity import (
    build_difference,
    difference_detail,
    stored_settings,
    video_list_difference,
)
from policy_bridge.dataset.decode import PreparedVideo, decoded_videos, prepare_video, video_frames
from policy_bridge.dataset.sources import (
    VideoList,
    mark_duplicates,
    source_entry,
    video_identity,
)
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


def _check_resumable(manifest: dict, settings: dict, encoders: dict, sources: list, out) -> None:
    for what, stored, now in (
        ("settings", stored_settings(manifest), settings),
        ("encoders", manifest.get("encoders"), encoders),
    ):
        detail = difference_detail(stored, now)
        if detail:
            raise UserInputError(
                f"{out}: was built with other {what} ({detail}); use a new --out or the same {what}"
            )
    previous = {s["path"]: s["hash"] for s in manifest["sources"]}
    now = {s["path"]: s["hash"] for s in sources}
    added, removed = sorted(now.keys() - previous.keys()), sorted(previous.keys() - now.keys())
    changed = sorted(p for p in now.keys() & previous.keys() if now[p] != previous[p])
    if added or removed or changed:
        what = "; ".join(
            f"{label} {paths[0]}" + (f" and {len(paths) - 1} more" if len(paths) > 1 else "")
            for label, paths in (("new:", added), ("gone:", removed), ("changed:", changed))
            if paths
        )
        raise UserInputError(
            f"{out}: was built from other videos ({what}); use a new --out, or delete {out} "
            "to build it again from these"
        )


def _verify_finished(manifest: dict, out: Path) -> list[str]:
    """Checks every finished source's shard; a bad one is set back to pending (rebuilt) and
    named in the list returned."""
    finished = [s for s in manifest["sources"] if s["status"] == DONE]
    damaged = []
    for source in progress(
        finished,
        desc="build-dataset: checking shards",
        unit="shard",
        file=sys.stderr,
        dynamic_ncols=True,
        leave=False,
        disable=not finished,
    ):
        problem = shard_problem(out, source)
        if problem:
            tqdm.write(f"warning: {source['path']}: {problem}; building it again", file=sys.stderr)
            source["status"] = PENDING
            source.pop("rows", None)
            damaged.append(source["path"])
    return damaged


@dataclasses.dataclass
class BuildReport:
    """What a run of ``build_dataset`` did, for its closing line."""

    manifest: dict
    built: int = 0  # Videos encoded by this run.
    rebuilt: list[str] = dataclasses.field(default_factory=list)  # Bad shards built again.
    checked: int = 0  # Finished shards verified intact.


@dataclasses.dataclass(frozen=True)
class Shard:
    """One of ``count`` processes of a build: it builds the videos whose episode number is
    ``index`` mod ``count``, into its own manifest and lock, so that processes sharing a DS/
    never write the same file."""

    index: int
    count: int

    @property
    def manifest_name(self) -> str:
        return shard_manifest_name(self.index, self.count)

    @property
    def lock_file(self) -> str:
        return f"{LOCK_FILE}.shard-{self.index}-of-{self.count}"

    def episodes(self, videos: int) -> list[int]:
        return list(range(self.index, videos, self.count))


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
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserInputError(f"{out}: exists and is not a directory; use a new --out")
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
            manifest, resumed = _start(out, manifest, episodes, shard)
            lock = lock_run_dir(out, lock_file=shard.lock_file)
            update_totals(manifest)
            write_json_atomic(out / shard.manifest_name, manifest)  # Seen by later shards.
        finally:
            check.release()
    else:
        manifest, resumed = _start(out, manifest, episodes, None)
        out.mkdir(parents=True, exist_ok=True)
        lock = lock_run_dir(out)
    try:
        report = BuildReport(manifest)
        if resumed:
            report.rebuilt = _verify_finished(manifest, out)
            report.checked = sum(s["status"] == DONE for s in manifest["sources"])
        name = shard.manifest_name if shard else MANIFEST_FILE
        if shard and not resumed and not _pending(manifest):
            print(f"build-dataset: {_nothing_to_build(shard, manifest)}", file=sys.stderr)
        report.built = _build_pending(manifest, paths, encoder, out, settings, decode_workers, name)
    finally:
        lock.release()
    if not shard and not any(s["status"] == DONE for s in manifest["sources"]):
        _remove_empty_build(out)
        raise UserInputError(
            f"{out}: no video gave a window (see the warnings above); nothing was kept"
        )
    return report


def _pending(manifest: dict) -> list[dict]:
    return [s for s in manifest["sources"] if s["status"] == PENDING]


def _nothing_to_build(shard: Shard, manifest: dict) -> str:
    sources, videos = manifest["sources"], manifest["shard"]["videos"]
    where = f"shard {shard.index} of {shard.count}: no videos to build"
    if not sources:
        return f"{where} ({shard.count} shards for {videos} videos)"
    return f"{where} (its {len(sources)} were skipped or are copies of others)"


def _start(out: Path, manifest: dict, episodes: list[int], shard: Shard | None):
    """(the manifest to continue, whether it was resumed): the one on disk when its build is
    this one, else the new one, once ``out`` may hold it."""
    name = shard.manifest_name if shard else MANIFEST_FILE
    if shard:  # Before all else: what the DS/ holds of another build is the news.
        _refuse_other_builds(out, manifest, name)
    if (out / name).is_file():
        previous = read_manifest(out, name, episodes)
        _check_resumable(
            previous, manifest["settings"], manifest["encoders"], manifest["sources"], out
        )
        if shard:
            _check_same_shard(out / name, previous, manifest["shard"])
        return previous, True
    if out.is_dir() and not _may_start_in(out, shard):
        raise UserInputError(
            f"{out}: exists, is not empty and holds no build manifest; use a new --out"
        )
    for source in manifest["sources"]:
        if source["status"] == SKIPPED:
            print(f"warning: {source['path']}: skipped: {source['reason']}", file=sys.stderr)
    mark_duplicates(manifest["sources"])
    return manifest, False


def _check_same_shard(path: Path, previous: dict, record: dict) -> None:
    """A rerun of a shard is the same shard of the same video list. A manifest written before
    shards recorded their list takes this run's (its own videos were compared already)."""
    stored = previous.get("shard")
    fields = ("index", "count", "videos")
    if not isinstance(stored, dict) or any(stored.get(f) != record[f] for f in fields):
        shown = {f: stored.get(f) for f in fields} if isinstance(stored, dict) else stored
        raise UserInputError(
            f"{path}: was built as {shown}, not {dict((f, record[f]) for f in fields)}"
        )
    if "video_list" not in stored:
        stored["video_list"] = record["video_list"]
    detail = video_list_difference(stored["video_list"], record["video_list"])
    if detail:
        raise UserInputError(
            f"{path}: was built from another video list ({detail}); use a new --out, or the "
            "videos it was built from"
        )


def _refuse_other_builds(out: Path, manifest: dict, own_name: str) -> None:
    """Refuses ``out`` when it holds a shard manifest of another build, naming the first
    difference."""
    for path in sorted(out.glob(SHARD_MANIFEST_GLOB)):
        if path.name == own_name:
            continue
        other = read_json(path)
        shard = other.get("shard") if isinstance(other, dict) else None
        if not isinstance(shard, dict) or not all(
            isinstance(other.get(field), dict) for field in ("settings", "encoders")
        ):
            raise UserInputError(f"{path}: not a shard manifest of a build; use a new --out")
        detail = build_difference(other, manifest)
        if detail:
            raise UserInputError(
                f"{out}: holds {path.name}, a shard of another build ({detail}); nothing was "
                "written; use a new --out, or the same settings, encoders, videos and shard "
                "count"
            )


def _may_start_in(out: Path, shard: Shard | None) -> bool:
    """A new build starts in an empty directory; a shard also beside other shards' files
    (of its own build: checked already), the joined manifest of an in-place merge among them."""
    entries = list(out.iterdir())
    if shard is None:
        return not entries
    merged = any(entry.match(SHARD_MANIFEST_GLOB) for entry in entries)
    return all(
        entry.name == SHARDS_DIR
        or (entry.name == MANIFEST_FILE and merged)
        or entry.match(SHARD_MANIFEST_GLOB)
        or entry.name.startswith(LOCK_FILE)
        or entry.name.startswith(".")  # Atomic writes' temporary files.
        for entry in entries
    )


def _remove_empty_build(out: Path) -> None:
    """Removes what a build without rows wrote (its manifest, lock and empty shard folder),
    so that a rerun with other videos starts afresh; anything else keeps ``out``."""
    for name in (MANIFEST_FILE, LOCK_FILE):
        (out / name).unlink(missing_ok=True)
    for folder in (out / SHARDS_DIR, out):
        with contextlib.suppress(OSError):  # Not empty: someone else's files stay.
            folder.rmdir()


def _build_pending(
    manifest, videos, encoder, out: Path, settings: BuildSettings, decode_workers: int, name: str
) -> int:
    """Encodes the pending sources; returns how many gave rows."""
    pending = _pending(manifest)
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


def update_totals(manifest: dict) -> None:
    """The manifest's rows, and the image-encoder calls per window over its built videos."""
    done = [s for s in manifest["sources"] if s["status"] == DONE]
    manifest["rows"] = sum(s["rows"] for s in done)
    frames = sum(s.get("frames_encoded", 0) for s in done)
    manifest["frames_encoded_per_window"] = round(frames / max(manifest["rows"], 1), 3)
