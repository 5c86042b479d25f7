"""A built dataset directory ``DS/`` (``steve-audio build-dataset``), read as one array set.

``DS/manifest.json`` lists every source video with its status; each finished video has a
shard ``DS/shards/NNNNN.npz`` with ``audio`` (n, 527), ``video`` (n, 512), ``episode`` (n,),
``start_s`` (n,) and, with ``--task-from-folder``, ``task`` (n,). Reading concatenates the
shards in episode order.
"""

from pathlib import Path

import numpy as np

from jaxclip.errors import UserInputError
from jaxclip.fileio import load_npz, memmap_npz, read_json
from jaxclip.row_shards import RowShards

MANIFEST_FILE = "manifest.json"
SHARDS_DIR = "shards"
DONE = "done"


def is_dataset_dir(path) -> bool:
    return Path(path).is_dir() and (Path(path) / MANIFEST_FILE).is_file()


def shard_path(dataset_dir, episode: int) -> Path:
    return Path(dataset_dir) / SHARDS_DIR / f"{episode:05d}.npz"


def read_manifest(dataset_dir) -> dict:
    manifest = read_json(Path(dataset_dir) / MANIFEST_FILE)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("sources"), list):
        raise UserInputError(f"{dataset_dir}: {MANIFEST_FILE} is not a build-dataset manifest")
    return manifest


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
