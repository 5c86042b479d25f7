"""The videos of a build: found under ``--videos`` (links followed) or read from a list file,
each with the identity the manifests record and the content hash that finds copies."""

import dataclasses
import errno
import os
import stat
import sys
from pathlib import Path

from jaxclip.data.dataset_dir import DUPLICATE, PENDING, SKIPPED
from jaxclip.errors import UserInputError
from jaxclip.fileio import file_digest

VIDEO_SUFFIXES = (".mp4", ".mkv", ".webm", ".mov", ".avi", ".m4v")


@dataclasses.dataclass(frozen=True)
class VideoList:
    """What ``collect_videos`` found: the videos in episode order, and the folders it did not
    search (a link back up, a second link to a folder already searched), each with why."""

    videos: list[Path]
    skipped_folders: list[dict] = dataclasses.field(default_factory=list)


def collect_videos(source) -> VideoList:
    """A directory (searched recursively for names with a video extension, following links to
    folders as the root itself is followed) or a text file of paths, one per line; every
    listed path must exist before any work starts. Entries that are not readable video files
    (directories, dangling links) are kept here and skipped, with their reason, by the
    build."""
    source = Path(source)
    if source.is_dir():
        found = find_videos(source)
        if not found.videos:
            raise UserInputError(f"{source}: no video files ({', '.join(VIDEO_SUFFIXES)})")
        for folder in found.skipped_folders:
            print(f"warning: {folder['path']}: not searched: {folder['reason']}", file=sys.stderr)
        return found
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
    return VideoList(videos)


def find_videos(root: Path) -> VideoList:
    """Every entry under ``root`` whose name has a video extension, in sorted path order.

    Links to folders are followed (disks and network mounts are linked into one folder), each
    real folder searched once: a link to a folder above it (a loop), or to one already
    searched through another path, is not followed and is listed with why."""
    videos: list[Path] = []
    skipped: list[dict] = []
    searched: dict[str, Path] = {}

    def search(folder: Path, ancestors: tuple[str, ...]) -> None:
        real = os.path.realpath(folder)
        if real in ancestors:
            reason = f"a link back to {searched[real]}, a folder it is inside (a loop)"
            skipped.append({"path": str(folder), "reason": reason})
            return
        if real in searched:
            reason = f"the same folder as {searched[real]}, searched already"
            skipped.append({"path": str(folder), "reason": reason})
            return
        searched[real] = folder
        try:
            entries = sorted(os.scandir(folder), key=lambda entry: entry.name)
        except OSError as error:
            skipped.append({"path": str(folder), "reason": f"cannot be read ({error.strerror})"})
            return
        for entry in entries:
            path = folder / entry.name
            if path.suffix.lower() in VIDEO_SUFFIXES:
                videos.append(path)
            if _is_folder(entry):
                search(path, (*ancestors, real))

    search(root, ())
    return VideoList(sorted(videos), skipped)


def _is_folder(entry: os.DirEntry) -> bool:
    try:
        return entry.is_dir(follow_symlinks=True)
    except OSError:  # A link loop of links (ELOOP): not a folder to search.
        return False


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


def listed_path(path: Path) -> str:
    """The path a manifest names a video by: the file itself, links resolved, or for an
    entry that is no readable file (a dangling link), the entry."""
    return os.path.abspath(path) if unusable_entry(path) else str(path.resolve())


def video_identity(path: Path) -> list:
    """[listed path, size, mtime in ns] of one video: what a stat says, without reading it.

    Every shard records it for the whole list, so that shards of another list, or a file
    renamed or replaced between two launches, are told apart. Hashing every video in every
    shard would read the whole collection once per shard; the content hash of each video
    (``source_entry``) is taken by the one shard that builds it."""
    if unusable_entry(path):
        return [listed_path(path), None, None]
    status = os.stat(path)
    return [listed_path(path), status.st_size, status.st_mtime_ns]


def source_entry(path: Path, episode: int) -> dict:
    """A video's manifest entry before it is built: pending, or skipped with the reason."""
    entry = {"path": listed_path(path), "episode": episode, "status": PENDING}
    problem = unusable_entry(path)
    if problem:
        return {**entry, "size": None, "hash": None, "status": SKIPPED, "reason": problem}
    return {**entry, "size": path.stat().st_size, "hash": file_digest(path)}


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
