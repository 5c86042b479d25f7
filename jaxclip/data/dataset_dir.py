"""A built dataset directory ``DS/`` (``steve-audio build-dataset``), read as one array set.

``DS/manifest.json`` lists every source video with its status; each finished video has a
shard ``DS/shards/NNNNN.npz`` with ``audio`` (n, 527), ``video`` (n, 512), ``episode`` (n,),
``start_s`` (n,) and, with ``--task-from-folder``, ``task`` (n,). Reading concatenates the
shards in episode order.
"""

from pathlib import Path

import numpy as np

from jaxclip.data.arrays import load_npz, memmap_npz
from jaxclip.data.row_shards import RowShards
from jaxclip.errors import UserInputError, option
from jaxclip.fileio import read_json

MANIFEST_FILE = "manifest.json"
# One process of a build split over N (``--num-shards N --shard-index I``) writes its own
# manifest; ``merge-dataset`` joins them into MANIFEST_FILE, its only writer.
SHARD_MANIFEST_GLOB = "manifest.shard-*-of-*.json"
SHARDS_DIR = "shards"
SHARD_ARRAYS = ("audio", "video", "episode", "start_s")  # Every shard's; ``task`` is optional.
DONE = "done"
SKIPPED = "skipped"
DUPLICATE = "duplicate"  # The same content as an earlier source (``duplicate_of``): not built.
PENDING = "pending"
STATUSES = (DONE, SKIPPED, DUPLICATE, PENDING)
# Field -> the types its value may have, for every source, and for sources of one status.
SOURCE_FIELDS = {"path": (str,), "episode": (int,), "status": (str,), "hash": (str, type(None))}
STATUS_FIELDS = {DONE: {"rows": (int,), "hash": (str,)}, DUPLICATE: {"duplicate_of": (int,)}}


def is_dataset_dir(path) -> bool:
    return Path(path).is_dir() and (Path(path) / MANIFEST_FILE).is_file()


def shard_path(dataset_dir, episode: int) -> Path:
    return Path(dataset_dir) / SHARDS_DIR / f"{episode:05d}.npz"


def shard_manifest_name(index: int, count: int) -> str:
    return f"manifest.shard-{index}-of-{count}.json"


def read_manifest(dataset_dir, name: str = MANIFEST_FILE, episodes=None) -> dict:
    """A manifest, every field the readers use checked for presence and type. ``episodes``:
    the episode each source must have, in order (default 0, 1, 2, ...; a shard's manifest
    lists every N-th)."""
    path = Path(dataset_dir) / name
    manifest = read_json(path)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("sources"), list):
        raise UserInputError(f"{path}: not a build-dataset manifest (no list of sources)")
    for name in ("settings", "encoders"):
        if not isinstance(manifest.get(name), dict):
            raise _damaged(path, f"its {name!r} field is missing or not an object")
    for number, source in enumerate(manifest["sources"]):
        if not isinstance(source, dict):
            raise _damaged(path, f"sources[{number}] is not an object")
        status = source.get("status")
        if status not in STATUSES:
            raise _damaged(path, f"sources[{number}] has status {status!r}, not one of {STATUSES}")
        for name, types in {**SOURCE_FIELDS, **STATUS_FIELDS.get(status, {})}.items():
            value = source.get(name, KeyError)
            if value is KeyError:
                raise _damaged(path, f"sources[{number}] has no {name!r} field")
            if not isinstance(value, types) or (isinstance(value, bool) and int in types):
                raise _damaged(
                    path,
                    f"sources[{number}] {name!r} is {type(value).__name__}, not "
                    + " or ".join(t.__name__ for t in types),
                )
        if episodes is not None and number >= len(episodes):
            continue  # More sources than this run has videos: the video comparison refuses.
        expected = number if episodes is None else episodes[number]
        if source["episode"] != expected:
            raise _damaged(path, f"sources[{number}] is numbered episode {source['episode']}")
    return manifest


def _damaged(path: Path, what: str) -> UserInputError:
    return UserInputError(
        f"{path}: damaged manifest: {what}; build the videos again into a new {option('out')}"
    )


def shard_problem(dataset_dir, source: dict) -> str | None:
    """Why a finished source's shard cannot be used (missing, corrupt, another row count), or
    None when it is intact: every byte checked against its CRC."""
    path = shard_path(dataset_dir, source["episode"])
    if not path.is_file():
        return "its shard is missing"
    try:
        arrays = memmap_npz(path)  # CRC-checked first.
    except UserInputError as error:
        return str(error).removeprefix(f"{path}: ")
    return array_length_problem({name: len(array) for name, array in arrays.items()}, source)


def array_length_problem(lengths: dict[str, int], source: dict) -> str | None:
    """Why a shard whose arrays have these {name: length} is not the finished ``source``'s:
    an array missing, arrays of unequal length, or another row count than the manifest's."""
    missing = [name for name in SHARD_ARRAYS if name not in lengths]
    if missing:
        return f"its shard has no {missing[0]!r} array"
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{name} {length}" for name, length in sorted(lengths.items()))
        return f"its arrays disagree in length ({listed})"
    (rows,) = set(lengths.values())
    if rows != source["rows"]:
        return f"its shard holds {rows} rows, the manifest says {source['rows']}"
    return None


def content_groups(manifest: dict) -> dict[int, int]:
    """Episode -> the first episode with the same content hash (itself when unique): copies
    of one video must land on one side of a split."""
    first: dict[str, int] = {}
    groups = {}
    for source in manifest["sources"]:
        episode, content = source["episode"], source["hash"]
        groups[episode] = first.setdefault(content, episode) if content else episode
    return groups


def load_dataset_dir(dataset_dir, mapped: bool = False) -> dict[str, np.ndarray]:
    """Every finished shard of ``DS/``, concatenated; an error if there is none. ``mapped``:
    the shards are memory-mapped and read as one (``RowShards``), never loaded whole."""
    manifest = read_manifest(dataset_dir)
    load = memmap_npz if mapped else load_npz
    shards = [
        load(shard_path(dataset_dir, source["episode"]))
        for source in manifest["sources"]
        if source.get("status") == DONE
    ]
    if not shards:
        raise UserInputError(f"{dataset_dir}: the dataset has no finished video yet")
    keys = sorted(set.intersection(*(set(shard) for shard in shards)))
    if mapped:
        return {key: RowShards([shard[key] for shard in shards]) for key in keys}
    return {key: np.concatenate([shard[key] for shard in shards]) for key in keys}
