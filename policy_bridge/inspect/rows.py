"""The dataset windows a report compares goals with: the video rows of a ``DS/`` (or of any
paired array file), with, where known, each row's episode, start time and source video."""

import dataclasses
import os
from pathlib import Path

import numpy as np

from jaxclip.data.dataset_dir import DONE, PENDING, is_dataset_dir, read_manifest
from jaxclip.data.pairs import load_arrays
from jaxclip.errors import UserInputError, option
from policy_bridge.dataset.build_identity import stored_settings
from policy_bridge.dataset.sources import collect_videos
from policy_bridge.inspect.videos import (
    FoundVideo,
    RecordedVideo,
    find_recorded_videos,
    numbered_videos,
)

# What a build uses unless told otherwise (BuildSettings): how the strips of rows whose
# file records no settings are read.
DEFAULT_SAMPLING, DEFAULT_RESIZE = "floor", "linear"


@dataclasses.dataclass(frozen=True)
class WindowRows:
    video: object  # (N, D) rows: an array, a memory map or RowShards.
    episode: np.ndarray | None
    start_s: np.ndarray | None
    task: list[str] | None
    # Episode -> what the build recorded of its video (a DS/), or the videos numbered in
    # order (rows with --videos-root and no record); None: no strips.
    recorded: dict[int, RecordedVideo] | None = None
    numbered: list[Path] | None = None
    videos_root: Path | None = None
    sampling: str = DEFAULT_SAMPLING
    resize: str = DEFAULT_RESIZE
    audio_stream: int = 0
    unfinished: int = 0  # Sources of a DS/ whose build has not finished.

    def __len__(self) -> int:
        return len(self.video)

    @property
    def dim(self) -> int:
        return int(self.video.shape[1])

    @property
    def has_frames(self) -> bool:
        return (
            self.episode is not None
            and self.start_s is not None
            and (self.recorded is not None or self.numbered is not None)
        )

    @property
    def root(self) -> Path | None:
        """The folder the page shows video paths relative to: ``videos_root`` (a list
        file's folder), else the folder every recorded video is under."""
        if self.videos_root is not None:
            return self.videos_root if self.videos_root.is_dir() else self.videos_root.parent
        if not self.recorded:
            return None
        parents = [str(entry.path.parent) for entry in self.recorded.values()]
        return Path(os.path.commonpath(parents))

    def place(self, row: int) -> tuple[int | None, float | None]:
        """(the row's episode, its window's start in seconds), each None where unknown."""
        episode = None if self.episode is None else int(self.episode[row])
        start = None if self.start_s is None else float(self.start_s[row])
        return episode, start

    def find_videos(self, episodes) -> dict[int, FoundVideo]:
        """Each episode's video, checked by content where the build recorded it."""
        if self.recorded is not None:
            return find_recorded_videos(self.recorded, episodes, self.videos_root)
        return numbered_videos(self.numbered, episodes)


def load_window_rows(data, videos_root=None, frames: bool = True) -> WindowRows:
    """The rows of ``data``: a ``DS/`` (its manifest records each episode's video: path,
    size and content hash, and the build's frame settings) or a paired file whose
    ``episode`` and ``start_s`` columns, with ``videos_root`` (a folder or list, as
    ``build-dataset --videos`` took it), place each row in its video. A ``DS/``'s videos are
    looked for by content under ``videos_root`` when they are not where it says.
    ``frames=False``: no strips, whatever is known."""
    data = Path(data)
    arrays = load_arrays(data, mapped=True)
    if "video" not in arrays:
        found = ", ".join(sorted(arrays)) or "nothing"
        raise UserInputError(f"{data}: no 'video' rows (found: {found})")
    video = arrays["video"]
    if video.ndim != 2 or len(video) == 0:
        raise UserInputError(f"{data}: video has shape {video.shape}, expected (N, D) with N > 0")
    columns = {}
    for name in ("episode", "start_s", "task"):
        if name in arrays:
            column = np.asarray(arrays[name])
            if column.shape != (len(video),):
                raise UserInputError(
                    f"{data}: {name} has shape {column.shape}, expected ({len(video)},)"
                )
            columns[name] = column
    task = [str(t) for t in columns["task"]] if "task" in columns else None
    settings, recorded, numbered, unfinished = {}, None, None, 0
    if is_dataset_dir(data):
        manifest = read_manifest(data)
        settings = stored_settings(manifest)
        recorded = {
            s["episode"]: RecordedVideo(Path(s["path"]), s.get("size"), s["hash"])
            for s in manifest["sources"]
            if s["status"] == DONE
        }
        unfinished = sum(s["status"] == PENDING for s in manifest["sources"])
    elif videos_root is not None:
        numbered = _numbered_videos(videos_root, columns.get("episode"), data)
    timed = "episode" in columns and "start_s" in columns
    if not frames or not timed:
        recorded = numbered = None
    return WindowRows(
        video,
        columns.get("episode"),
        columns.get("start_s"),
        task,
        recorded,
        numbered,
        None if videos_root is None else Path(videos_root),
        settings.get("frame_sampling", DEFAULT_SAMPLING),
        settings.get("resize", DEFAULT_RESIZE),
        settings.get("audio_stream", 0),
        unfinished,
    )


def _numbered_videos(root, episodes, data: Path) -> list[Path]:
    """The videos as ``build-dataset`` numbered them: the sorted search of a folder, or the
    lines of a list."""
    if episodes is None:
        raise UserInputError(f"{data}: no 'episode' column to find each row's video by")
    found = collect_videos(root).videos
    last = int(episodes.max())
    if last >= len(found):
        raise UserInputError(
            f"{root}: holds {len(found)} videos, but {data} has rows of episode {last}; give "
            f"the {option('videos')} that built it"
        )
    return found
