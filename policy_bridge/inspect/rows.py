"""The dataset windows a report compares goals with: the video rows of a ``DS/`` (or of any
paired array file), with, where known, each row's episode, start time and source video."""

import dataclasses
from pathlib import Path

import numpy as np

from jaxclip.data.dataset_dir import is_dataset_dir, read_manifest
from jaxclip.data.pairs import load_arrays
from jaxclip.errors import UserInputError
from policy_bridge.dataset.build_identity import stored_settings
from policy_bridge.dataset.sources import collect_videos

# What a build uses unless told otherwise (BuildSettings): how the strips of rows whose
# file records no settings are read.
DEFAULT_SAMPLING, DEFAULT_RESIZE = "floor", "linear"


@dataclasses.dataclass(frozen=True)
class WindowRows:
    video: object  # (N, D) rows: an array, a memory map or RowShards.
    episode: np.ndarray | None
    start_s: np.ndarray | None
    task: list[str] | None
    videos: dict[int, Path] | None  # Episode -> its video; None: no strips.
    sampling: str = DEFAULT_SAMPLING
    resize: str = DEFAULT_RESIZE

    def __len__(self) -> int:
        return len(self.video)

    @property
    def dim(self) -> int:
        return int(self.video.shape[1])

    def source(self, row: int) -> tuple[Path | None, float | None]:
        """(the row's video, its window's start in seconds), each None where unknown."""
        if self.episode is None or self.start_s is None:
            return None, None
        start = float(self.start_s[row])
        return (self.videos or {}).get(int(self.episode[row])), start


def load_window_rows(data, videos_root=None, frames: bool = True) -> WindowRows:
    """The rows of ``data``: a ``DS/`` (its manifest names each episode's video and the
    build's frame settings) or a paired file whose ``episode`` and ``start_s`` columns, with
    ``videos_root`` (a folder or list, as ``build-dataset --videos`` took it), place each
    row in its video. ``frames=False``: no strips, whatever is known."""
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
    sampling, resize, videos = DEFAULT_SAMPLING, DEFAULT_RESIZE, None
    if is_dataset_dir(data):
        manifest = read_manifest(data)
        settings = stored_settings(manifest)
        sampling = settings.get("frame_sampling", DEFAULT_SAMPLING)
        resize = settings.get("resize", DEFAULT_RESIZE)
        videos = {s["episode"]: Path(s["path"]) for s in manifest["sources"]}
    if videos_root is not None:
        videos = _numbered_videos(videos_root, columns.get("episode"), data)
    if not frames or "episode" not in columns or "start_s" not in columns:
        videos = None
    return WindowRows(
        video, columns.get("episode"), columns.get("start_s"), task, videos, sampling, resize
    )


def _numbered_videos(root, episodes, data: Path) -> dict[int, Path]:
    """Episode -> video as ``build-dataset`` numbered them: the sorted search of a folder,
    or the lines of a list."""
    if episodes is None:
        raise UserInputError(f"{data}: no 'episode' column to find each row's video by")
    found = collect_videos(root).videos
    last = int(episodes.max())
    if last >= len(found):
        raise UserInputError(
            f"{root}: holds {len(found)} videos, but {data} has rows of episode {last}; give "
            "the --videos that built it"
        )
    return dict(enumerate(found))
