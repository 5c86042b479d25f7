"""Which file holds each episode's video, checked by content: a strip is read only from a file
whose size and content hash are the ones the build recorded, so a report shows the right
frames or says why it shows none.

A ``DS/`` manifest records each source's path, size and BLAKE2b hash. A video is taken from
its recorded path when that file still has the recorded content; otherwise, with a folder or
list of relocated videos (``--videos-root``), from the one among them with that content.
Sizes are compared first, so a file is hashed only when its size matches, and each file at
most once. A match by name alone is never taken: ``clip1.mp4`` exists in every task folder.
"""

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path

from jaxclip.fileio import file_digest
from policy_bridge.dataset.sources import collect_videos


@dataclasses.dataclass(frozen=True)
class RecordedVideo:
    """What the build recorded of one episode's video."""

    path: Path
    size: int | None
    digest: str | None


@dataclasses.dataclass(frozen=True)
class FoundVideo:
    """Where an episode's video is now (``path``), or why it cannot be shown (``problem``)."""

    path: Path | None
    problem: str | None = None
    verified: bool = True  # False: numbered from a list, no recorded content to check.


class ContentIndex:
    """Files found by content: the size of every candidate is read once, and a file is
    hashed only when its size is wanted, at most once. ``hash_file`` is the content hash
    (``file_digest``, the builder's), taken as a parameter so tests count the files read."""

    def __init__(self, candidates: list[Path], hash_file: Callable[[Path], str] = file_digest):
        self.candidates = candidates
        self.hash_file = hash_file
        self._sizes: dict[Path, int | None] | None = None
        self._digests: dict[Path, str] = {}

    def size_of(self, path: Path) -> int | None:
        try:
            return os.stat(path).st_size if Path(path).is_file() else None
        except OSError:
            return None

    def digest_of(self, path: Path) -> str | None:
        real = Path(os.path.realpath(path))
        if real not in self._digests:
            try:
                self._digests[real] = self.hash_file(real)
            except OSError:
                return None
        return self._digests[real]

    def holds(self, path: Path, recorded: RecordedVideo) -> bool:
        """Whether ``path`` has the recorded size and content."""
        return self.size_of(path) == recorded.size and self.digest_of(path) == recorded.digest

    def find(self, recorded: RecordedVideo) -> Path | None:
        """The first candidate (in the order given) with the recorded content, or None."""
        if self._sizes is None:
            self._sizes = {path: self.size_of(path) for path in self.candidates}
        for path, size in self._sizes.items():
            if size == recorded.size and self.digest_of(path) == recorded.digest:
                return path
        return None


def find_recorded_videos(
    recorded: dict[int, RecordedVideo],
    episodes,
    videos_root=None,
    hash_file: Callable[[Path], str] = file_digest,
) -> dict[int, FoundVideo]:
    """Each of ``episodes``' video, from the build's record: its recorded path if the file
    there still has the recorded content, else the file of ``videos_root`` that has it."""
    candidates = collect_videos(videos_root).videos if videos_root is not None else []
    index = ContentIndex(candidates, hash_file)
    found = {}
    for episode in sorted(set(episodes)):
        entry = recorded.get(episode)
        if entry is None:
            found[episode] = FoundVideo(None, f"episode {episode} names no video")
            continue
        if entry.digest is None:
            found[episode] = FoundVideo(None, f"the build recorded no content hash of {entry.path}")
            continue
        if index.holds(entry.path, entry):
            found[episode] = FoundVideo(entry.path)
            continue
        moved = index.find(entry)
        if moved is not None:
            found[episode] = FoundVideo(moved)
            continue
        found[episode] = FoundVideo(None, _why_not(entry, videos_root, index))
    return found


def _why_not(entry: RecordedVideo, videos_root, index: ContentIndex) -> str:
    here = index.size_of(entry.path) is not None
    what = (
        f"{entry.path} holds other content than the build read"
        if here
        else f"{entry.path} is no longer there"
    )
    if videos_root is None:
        return what
    return f"{what}, and no video under {videos_root} has its content"


def numbered_videos(found: list[Path], episodes) -> dict[int, FoundVideo]:
    """Episode -> video by the position in a list, for rows that record no content to check
    (an ``.npz`` with ``episode`` and ``start_s``): numbered as ``build-dataset`` numbered
    them, shown as unverified."""
    result = {}
    for episode in sorted(set(episodes)):
        path = found[episode]
        problem = None if path.is_file() else f"{path} is no longer there"
        result[episode] = FoundVideo(None if problem else path, problem, verified=False)
    return result
