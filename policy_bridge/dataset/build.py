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
import errno
import hashlib
import os
import stat
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from jaxclip import __version__
from jaxclip.data.dataset_dir import (
    DONE,
    DUPLICATE,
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
from jaxclip.fileio import save_npz_atomic, write_json_atomic
from jaxclip.progress import progress
from jaxclip.runlock import LOCK_FILE, lock_run_dir
from jaxclip.train.crash_hook import crash_point
from policy_bridge.dataset.decode import PreparedVideo, decoded_videos, prepare_video, video_frames
from policy_bridge.dataset.window_encoder import EncoderCalls
from policy_bridge.media.timeline import MediaError

VIDEO_SUFFIXES = (".mp4", ".mkv", ".webm", ".mov", ".avi", ".m4v")


@dataclasses.dataclass(frozen=True)
class BuildSettings:
    """Everything that shapes the rows; a resumed build must use the same."""

    skip_seconds: float = 120.0  # The paper skips every video's first 2 minutes (intros).
    overlap: float = 0.75  # 1 s windows every 0.25 s.
    frame_sampling: str = "floor"  # Which 16 of a window's 32 timeline frames.
    resize: str = "linear"  # cv2's filter to 160x256: linear (MineCLIP's, STEVE-1's) or area.
    audio_stream: int = 0  # Which audio stream: recordings with a microphone track have two.
    task_from_folder: bool = False  # Label rows with the video's parent folder name.
    # What the encoders computed in: float32, or under --autocast bfloat16 (CPU) or float16
    # (CUDA). Rows of different precisions never share a DS/.
    encoder_precision: str = "float32"


# Manifests written before a setting existed were built with its default.
SETTINGS_ADDED_SINCE = {"encoder_precision": "float32"}


def file_digest(path, chunk_size: int = 1 << 22) -> str:
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as handle:
        while chunk := handle.read(chunk_size):
            digest.update(chunk)
    return digest.hexdigest()


def collect_videos(source) -> list[Path]:
    """A directory (searched recursively for names with a video extension) or a text file of
    paths, one per line; every listed path must exist before any work starts. Entries that
    are not readable video files (directories, dangling links) are kept here and skipped,
    with their reason, by the build."""
    source = Path(source)
    if source.is_dir():
        videos = sorted(p for p in source.rglob("*") if p.suffix.lower() in VIDEO_SUFFIXES)
        if not videos:
            raise UserInputError(f"{source}: no video files ({', '.join(VIDEO_SUFFIXES)})")
        return videos
    if not source.is_file():
        raise UserInputError(f"{source}: no such directory or list file")
    try:
        lines = source.read_text().splitlines()
    except UnicodeDecodeError:
        raise UserInputError(f"{source}: not a text list of video paths") from None
    videos = []
    for number, line in enumerate(lines, start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        path = Path(line.strip())
        path = path if path.is_absolute() else source.parent / path
        if not os.path.lexists(path):
            raise UserInputError(f"{source}: line {number} names a missing file: {line.strip()}")
        videos.append(path)
    if not videos:
        raise UserInputError(f"{source}: lists no videos")
    return videos


def unusable_entry(path: Path) -> str | None:
    """Why ``path`` cannot be read as a video file at all, or None."""
    try:
        mode = os.stat(path).st_mode
    except OSError as error:
        if error.errno == errno.ELOOP:
            return "a symbolic link loop"
        if error.errno == errno.ENOENT and os.path.islink(path):
            return f"a dangling symbolic link (to {os.readlink(path)})"
        return f"cannot be read ({error.strerror})"
    if stat.S_ISDIR(mode):
        return "a directory, not a video file"
    if not stat.S_ISREG(mode):
        return "not a regular file"
    if not os.access(path, os.R_OK):
        return "cannot be read (permission denied)"
    return None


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


def _source_entry(path: Path, episode: int) -> dict:
    entry = {"path": os.path.abspath(path), "episode": episode, "status": PENDING}
    problem = unusable_entry(path)
    if problem:
        return {**entry, "size": None, "hash": None, "status": SKIPPED, "reason": problem}
    return {
        **entry,
        "path": str(path.resolve()),
        "size": path.stat().st_size,
        "hash": file_digest(path),
    }


def mark_duplicates(sources: list[dict]) -> None:
    """Sources whose content hash an earlier source has are one source: the first is built,
    the others are listed with ``duplicate_of`` and never give rows."""
    first: dict[str, dict] = {}
    for source in sources:
        if source["status"] != PENDING:
            continue
        original = first.setdefault(source["hash"], source)
        if original is not source:
            source.update(status=DUPLICATE, duplicate_of=original["episode"])
            print(
                f"warning: {source['path']}: the same content as {original['path']}; built once",
                file=sys.stderr,
            )


def _check_resumable(manifest: dict, settings: dict, encoders: dict, sources: list, out) -> None:
    stored = manifest.get("settings")
    if isinstance(stored, dict):
        stored = {**SETTINGS_ADDED_SINCE, **stored}
    if stored != settings:
        raise UserInputError(
            f"{out}: was built with other settings ({stored}); use a new --out or the same settings"
        )
    if manifest.get("encoders") != encoders:
        raise UserInputError(
            f"{out}: was built with other encoders (their file hashes differ); use a new --out "
            "or the same encoder files"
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
    """Builds or continues ``out``. A build where no video gives a window leaves no ``out``
    (a shard's build keeps its manifest: the merge decides)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserInputError(f"{out}: exists and is not a directory; use a new --out")
    episodes = shard.episodes(len(videos)) if shard else list(range(len(videos)))
    sources = [_source_entry(videos[episode], episode) for episode in episodes]
    settings_record = dataclasses.asdict(settings)
    manifest = {
        "tool": "steve-audio",
        "version": __version__,
        "settings": settings_record,
        "encoders": encoders,
        "sources": sources,
    }
    if shard:
        manifest["shard"] = {"index": shard.index, "count": shard.count, "videos": len(videos)}
    name = shard.manifest_name if shard else MANIFEST_FILE
    resumed = (out / name).is_file()
    if resumed:
        previous = read_manifest(out, name, episodes)
        _check_resumable(previous, settings_record, encoders, sources, out)
        if previous.get("shard") != manifest.get("shard"):
            raise UserInputError(
                f"{out}/{name}: was built as {previous.get('shard')}, not {manifest['shard']}"
            )
        manifest = previous
    elif out.is_dir() and not _may_start_in(out, shard):
        raise UserInputError(
            f"{out}: exists, is not empty and holds no build manifest; use a new --out"
        )
    else:
        for source in sources:
            if source["status"] == SKIPPED:
                print(f"warning: {source['path']}: skipped: {source['reason']}", file=sys.stderr)
        mark_duplicates(sources)
    out.mkdir(parents=True, exist_ok=True)
    lock = lock_run_dir(out, lock_file=shard.lock_file if shard else LOCK_FILE)
    try:
        report = BuildReport(manifest)
        if resumed:
            report.rebuilt = _verify_finished(manifest, out)
            finished = sum(s["status"] == DONE for s in manifest["sources"])
            report.checked = finished
        report.built = _build_pending(
            manifest, videos, encoder, out, settings, decode_workers, name
        )
    finally:
        lock.release()
    if not shard and not any(s["status"] == DONE for s in manifest["sources"]):
        _remove_empty_build(out)
        raise UserInputError(
            f"{out}: no video gave a window (see the warnings above); nothing was kept"
        )
    return report


def _may_start_in(out: Path, shard: Shard | None) -> bool:
    """A new build starts in an empty directory; a shard also beside other shards' files."""
    entries = list(out.iterdir())
    if shard is None:
        return not entries
    return all(
        entry.name == SHARDS_DIR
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
    pending = [s for s in manifest["sources"] if s["status"] == PENDING]
    kept = len(manifest["sources"]) - len(pending)
    if kept and pending:
        print(f"build-dataset: {kept} videos already done, {len(pending)} to go", file=sys.stderr)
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
