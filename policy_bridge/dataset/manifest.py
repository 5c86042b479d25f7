"""A build's manifest: where a build may start, whether the one on disk is this build's to
continue, which of its finished shards still hold, and the totals it records.

``build-dataset`` (``policy_bridge.dataset.build``) writes the manifest after every video; these
are the decisions about it, each a function of the manifest and what ``out`` holds.
"""

import contextlib
import dataclasses
import sys
from pathlib import Path

from tqdm import tqdm

from jaxclip.data.dataset_dir import (
    DONE,
    MANIFEST_FILE,
    PENDING,
    SHARD_MANIFEST_GLOB,
    SHARDS_DIR,
    SKIPPED,
    read_manifest,
    shard_manifest_name,
    shard_problem,
)
from jaxclip.errors import UserInputError, option
from jaxclip.fileio import read_json
from jaxclip.progress import progress
from jaxclip.runlock import LOCK_FILE
from policy_bridge.dataset.build_identity import (
    build_difference,
    difference_detail,
    stored_settings,
    video_list_difference,
)
from policy_bridge.dataset.sources import mark_duplicates

NEW_OUT = f"use a new {option('out')}"  # The way out of a refusal: another DS/.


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


def check_resumable(manifest: dict, settings: dict, encoders: dict, sources: list, out) -> None:
    for what, stored, now in (
        ("settings", stored_settings(manifest), settings),
        ("encoders", manifest.get("encoders"), encoders),
    ):
        detail = difference_detail(stored, now)
        if detail:
            raise UserInputError(
                f"{out}: was built with other {what} ({detail}); {NEW_OUT} or the same {what}"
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
            f"{out}: was built from other videos ({what}); {NEW_OUT}, or delete {out} "
            "to build it again from these"
        )


def verify_finished(manifest: dict, out: Path) -> list[str]:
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


def pending_sources(manifest: dict) -> list[dict]:
    return [s for s in manifest["sources"] if s["status"] == PENDING]


def nothing_to_build(shard: Shard, manifest: dict) -> str:
    sources, videos = manifest["sources"], manifest["shard"]["videos"]
    where = f"shard {shard.index} of {shard.count}: no videos to build"
    if not sources:
        return f"{where} ({shard.count} shards for {videos} videos)"
    return f"{where} (its {len(sources)} were skipped or are copies of others)"


def start_manifest(out: Path, manifest: dict, episodes: list[int], shard: Shard | None):
    """(the manifest to continue, whether it was resumed): the one on disk when its build is
    this one, else the new one, once ``out`` may hold it."""
    name = shard.manifest_name if shard else MANIFEST_FILE
    if shard:  # Before all else: what the DS/ holds of another build is the news.
        refuse_other_builds(out, manifest, name)
    if (out / name).is_file():
        previous = read_manifest(out, name, episodes)
        check_resumable(
            previous, manifest["settings"], manifest["encoders"], manifest["sources"], out
        )
        if shard:
            check_same_shard(out / name, previous, manifest["shard"])
        return previous, True
    if out.is_dir() and not may_start_in(out, shard):
        raise UserInputError(f"{out}: exists, is not empty and holds no build manifest; {NEW_OUT}")
    for source in manifest["sources"]:
        if source["status"] == SKIPPED:
            print(f"warning: {source['path']}: skipped: {source['reason']}", file=sys.stderr)
    mark_duplicates(manifest["sources"])
    return manifest, False


def check_same_shard(path: Path, previous: dict, record: dict) -> None:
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
            f"{path}: was built from another video list ({detail}); {NEW_OUT}, or the "
            "videos it was built from"
        )


def refuse_other_builds(out: Path, manifest: dict, own_name: str) -> None:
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
            raise UserInputError(f"{path}: not a shard manifest of a build; {NEW_OUT}")
        detail = build_difference(other, manifest)
        if detail:
            raise UserInputError(
                f"{out}: holds {path.name}, a shard of another build ({detail}); nothing was "
                f"written; {NEW_OUT}, or the same settings, encoders, videos and shard "
                "count"
            )


def may_start_in(out: Path, shard: Shard | None) -> bool:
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


def remove_empty_build(out: Path) -> None:
    """Removes what a build without rows wrote (its manifest, lock and empty shard folder),
    so that a rerun with other videos starts afresh; anything else keeps ``out``."""
    for name in (MANIFEST_FILE, LOCK_FILE):
        (out / name).unlink(missing_ok=True)
    for folder in (out / SHARDS_DIR, out):
        with contextlib.suppress(OSError):  # Not empty: someone else's files stay.
            folder.rmdir()


def update_totals(manifest: dict) -> None:
    """The manifest's rows, and the image-encoder calls per window over its built videos."""
    done = [s for s in manifest["sources"] if s["status"] == DONE]
    manifest["rows"] = sum(s["rows"] for s in done)
    frames = sum(s.get("frames_encoded", 0) for s in done)
    manifest["frames_encoded_per_window"] = round(frames / max(manifest["rows"], 1), 3)
