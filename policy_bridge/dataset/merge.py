"""``merge-dataset``: the shards of a build split over processes, joined into one DS/.

Each process of ``build-dataset --num-shards N --shard-index I`` wrote its own manifest
(``manifest.shard-I-of-N.json``) and the shard files of its episodes. The merge checks that
the N manifests are one build (the same shard count, settings, encoders and video list: every
video's path, size and modification time; every index once; each shard's own entries those of
the list; every video finished), checks every shard file of every finished video (present,
its CRCs, every array of the manifest's row count), and writes the joined ``manifest.json``,
the only file it writes in a DS/ it reads; a new ``--out`` gets the shard files too, and may
hold nothing else. Its result is the manifest a single process writes:
a video whose content an earlier episode (of any shard) has is listed as that episode's
duplicate, and its rows are left out, as one process would not have built it.
"""

import os
import re
import shutil
import sys
from pathlib import Path

from jaxclip import __version__
from jaxclip.data.dataset_dir import (
    DONE,
    DUPLICATE,
    MANIFEST_FILE,
    PENDING,
    SHARD_MANIFEST_GLOB,
    SHARDS_DIR,
    read_manifest,
    shard_path,
    shard_problem,
)
from jaxclip.errors import UserInputError, option
from jaxclip.fileio import (
    atomic_dir,
    atomic_path,
    check_out_dir,
    read_json,
    write_json_atomic,
)
from jaxclip.runlock import lock_run_dir
from policy_bridge.dataset.build_identity import build_difference

ENTRY_FIELDS = ("path", "episode", "status", "size", "hash")  # A source before it is built.
SHARD_NAME = re.compile(r"\d{5,}\.npz|\..*")  # A shard file, or an atomic write's temporary.


def shard_manifests(inputs) -> dict[int, tuple[Path, dict]]:
    """{shard index: (its DS/, its manifest)} over the inputs, each read and checked."""
    found: dict[int, tuple[Path, dict]] = {}
    for folder in map(Path, inputs):
        if not folder.is_dir():
            raise UserInputError(f"{folder}: no such directory")
        names = sorted(path.name for path in folder.glob(SHARD_MANIFEST_GLOB))
        if not names:
            raise UserInputError(f"{folder}: holds no shard manifest ({SHARD_MANIFEST_GLOB})")
        for name in names:
            record = read_json(folder / name)
            shard = record.get("shard") if isinstance(record, dict) else None
            fields = ("index", "count", "videos")
            valid = isinstance(shard, dict) and all(
                type(shard.get(field)) is int and shard[field] >= 0 for field in fields
            )
            if not valid or not shard["index"] < shard["count"]:
                raise UserInputError(f"{folder / name}: has no valid 'shard' record of its build")
            episodes = list(range(shard["index"], shard["videos"], shard["count"]))
            manifest = read_manifest(folder, name, episodes)
            _check_video_list(folder / name, manifest)
            if shard["index"] in found:
                raise UserInputError(
                    f"{folder / name}: shard {shard['index']} is also in {found[shard['index']][0]}"
                )
            found[shard["index"]] = (folder, manifest)
    return found


def _check_one_build(found: dict[int, tuple[Path, dict]]) -> int:
    """The shards' count, once every shard is there, finished and of the same build."""
    (first_dir, first), *_ = found.values()
    count = first["shard"]["count"]
    for index, (folder, manifest) in sorted(found.items()):
        where = folder / manifest_name(manifest)
        first_index = first["shard"]["index"]
        detail = build_difference(manifest, first, ("here", f"in shard {first_index}"))
        if detail:
            raise UserInputError(
                f"{where}: belongs to another build than {first_dir / manifest_name(first)} "
                f"({detail})"
            )
        pending = [s["path"] for s in manifest["sources"] if s["status"] == PENDING]
        if pending:
            raise UserInputError(
                f"{where}: shard {index} is unfinished ({len(pending)} videos to go, first "
                f"{pending[0]}); rerun its build-dataset command"
            )
    missing = sorted(set(range(count)) - set(found))
    if missing:
        raise UserInputError(
            f"shards {', '.join(map(str, missing))} of {count} are missing; build them, or name "
            "the DS/ that holds them"
        )
    return count


def _check_video_list(where: Path, manifest: dict) -> None:
    """A shard manifest records the build's whole video list, and its own entries are the
    list's: the merge compares the lists, and a shard's rows are those of its list's videos."""
    shard = manifest["shard"]
    video_list = shard.get("video_list")
    if video_list is None:
        raise UserInputError(
            f"{where}: records no video list (an earlier version wrote it); rerun its "
            "build-dataset command, which records it"
        )
    if not isinstance(video_list, list) or len(video_list) != shard["videos"]:
        raise UserInputError(f"{where}: damaged manifest: its video list is not of its videos")
    for source in manifest["sources"]:
        listed = video_list[source["episode"]]
        if not isinstance(listed, list) or listed[:2] != [source["path"], source.get("size")]:
            raise UserInputError(
                f"{where}: damaged manifest: episode {source['episode']} is {source['path']}, "
                f"its video list says {listed}"
            )


def manifest_name(manifest: dict) -> str:
    shard = manifest["shard"]
    return f"manifest.shard-{shard['index']}-of-{shard['count']}.json"


def joined_manifest(found: dict[int, tuple[Path, dict]]) -> tuple[dict, dict[int, Path]]:
    """(the single-process manifest, {episode: the DS/ holding its shard file})."""
    count = _check_one_build(found)
    first = found[0][1]
    videos = first["shard"]["videos"]
    sources = [found[episode % count][1]["sources"][episode // count] for episode in range(videos)]
    holder = {episode: found[episode % count][0] for episode in range(videos)}
    original: dict[str, int] = {}
    joined = []
    for source in sources:
        if source["hash"] is None:  # Unusable at collection: skipped, never hashed.
            joined.append(source)
            continue
        first_episode = original.setdefault(source["hash"], source["episode"])
        if first_episode == source["episode"]:
            joined.append(source)
            continue
        # A copy of an earlier episode, perhaps of another shard: listed as one process
        # lists it, as that episode's duplicate, without the rows its shard may have built.
        if source["status"] != DUPLICATE:
            print(
                f"warning: {source['path']}: the same content as episode {first_episode}; "
                "its rows are left out",
                file=sys.stderr,
            )
        entry = {field: source[field] for field in ENTRY_FIELDS}
        joined.append({**entry, "status": DUPLICATE, "duplicate_of": first_episode})
    done = [s for s in joined if s["status"] == DONE]
    rows = sum(s["rows"] for s in done)
    frames = sum(s.get("frames_encoded", 0) for s in done)
    manifest = {
        "tool": "steve-audio",
        "version": __version__,
        "settings": first["settings"],
        "encoders": first["encoders"],
        "sources": joined,
        "rows": rows,
        "frames_encoded_per_window": round(frames / max(rows, 1), 3),
    }
    if "skipped_folders" in first:
        manifest["skipped_folders"] = first["skipped_folders"]
    return manifest, holder


def merge_datasets(inputs, out) -> dict:
    """Joins the shard builds in ``inputs`` into ``out`` (one of them, or a new DS/, which
    gets a copy of every shard file); returns the joined manifest."""
    out = Path(out)
    manifest, holder = joined_manifest(shard_manifests(inputs))
    done = [s for s in manifest["sources"] if s["status"] == DONE]
    if not done:
        raise UserInputError("no video of any shard gave a window; nothing to merge")
    for source in done:
        problem = shard_problem(holder[source["episode"]], source)
        if problem:
            raise UserInputError(f"{source['path']}: {problem}; rerun the shard that built it")
    check_out_dir(out, f"use a new {option('out')}")
    if out.is_dir():
        foreign = foreign_entry(out, is_input=any(out.samefile(p) for p in map(Path, inputs)))
        if foreign:
            raise UserInputError(
                f"{out}: is not empty and holds files the merge does not write (such as "
                f"{foreign}); use a new {option('out')}"
            )
    if (out / MANIFEST_FILE).is_file() and read_json(out / MANIFEST_FILE) != manifest:
        raise UserInputError(f"{out}: already holds another build's {MANIFEST_FILE}")
    if out.is_dir():  # One of the inputs, or a merge that was stopped: filled in place.
        lock = lock_run_dir(out)
        try:
            _write_merge(out, manifest, done, holder)
        finally:
            lock.release()
        return manifest
    try:
        with atomic_dir(out) as made:  # A new DS/ appears whole or not at all.
            _write_merge(made, manifest, done, holder)
    except FileExistsError:
        raise UserInputError(
            f"{out}: another process created it meanwhile; use a new {option('out')}"
        ) from None
    return manifest


def _write_merge(out: Path, manifest: dict, done: list[dict], holder: dict) -> None:
    for source in done:
        _place_shard(holder[source["episode"]], out, source["episode"])
    write_json_atomic(out / MANIFEST_FILE, manifest)


def foreign_entry(out: Path, is_input: bool) -> str | None:
    """The first entry of ``out`` that no merge writes, or None: a merge writes the joined
    manifest, shard files under shards/, its lock and atomic writes' temporary files; an
    input DS/ also holds the shard manifests and shard locks of its build."""
    for entry in sorted(out.iterdir()):
        name = entry.name
        shard_manifest = is_input and entry.match(SHARD_MANIFEST_GLOB)
        if name == MANIFEST_FILE or name.startswith(".") or shard_manifest:
            continue
        if name == SHARDS_DIR and entry.is_dir() and not entry.is_symlink():
            stray = [p.name for p in sorted(entry.iterdir()) if not SHARD_NAME.fullmatch(p.name)]
            if stray:
                return f"{SHARDS_DIR}/{stray[0]}"
            continue
        return name
    return None


def _place_shard(source_dir: Path, out: Path, episode: int) -> None:
    """The episode's shard file in ``out``: already there, a hard link, or a copy."""
    source, target = shard_path(source_dir, episode), shard_path(out, episode)
    if target.exists() and os.path.samefile(source, target):
        return
    with atomic_path(target) as tmp:
        os.unlink(tmp)  # The link needs the name free.
        try:
            os.link(source, tmp)
        except OSError:  # Another filesystem, or one without hard links.
            shutil.copyfile(source, tmp)
