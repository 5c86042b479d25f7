"""Checkpoints: a pytree of arrays plus JSON metadata in one atomically written .npz.

Leaves are stored under their pytree path (``['params']['audio']['layers'][0]['weights']``),
and restored into a template of the same structure, so every shape and dtype is checked.
"""

import json

import jax
import numpy as np

from jaxclip.crash_hook import crash_point
from jaxclip.data.arrays import load_npz
from jaxclip.errors import UserInputError
from jaxclip.fileio import save_npz_atomic

META_KEY = "__meta__"


def flatten_tree(tree) -> dict[str, np.ndarray]:
    """Leaf path -> host array."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def save_checkpoint(path, tree, meta: dict) -> None:
    """Writes ``tree`` and ``meta`` atomically: a crash leaves the previous checkpoint whole."""
    arrays = flatten_tree(jax.device_get(tree))
    arrays[META_KEY] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)
    save_npz_atomic(
        path, arrays, before_rename=lambda: crash_point("checkpoint-unrenamed", meta.get("epoch"))
    )


def read_checkpoint(path) -> tuple[dict[str, np.ndarray], dict]:
    """Returns the flat arrays and the metadata of a checkpoint file."""
    arrays = load_npz(path)
    if META_KEY not in arrays:
        raise UserInputError(f"{path}: not a checkpoint of this project (no metadata)")
    try:
        meta = json.loads(arrays.pop(META_KEY).tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise UserInputError(
            f"{path}: its metadata is not UTF-8 JSON; corrupt checkpoint"
        ) from None
    if not isinstance(meta, dict) or not isinstance(meta.get("epoch"), int):
        raise UserInputError(f"{path}: its metadata is not a JSON object with an epoch")
    return arrays, meta


def restore_tree(arrays: dict[str, np.ndarray], template, source: str):
    """Fills ``template``'s structure with ``arrays``; every key, shape and dtype must match."""
    paths_and_leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    expected = [jax.tree_util.keystr(path) for path, _ in paths_and_leaves]
    missing = sorted(set(expected) - set(arrays))
    unused = sorted(set(arrays) - set(expected))
    if missing or unused:
        raise UserInputError(
            f"{source}: checkpoint layout differs (missing {missing[:3]}, unexpected {unused[:3]})"
        )
    leaves = []
    for key, (_, like) in zip(expected, paths_and_leaves, strict=True):
        array = arrays[key]
        if array.shape != like.shape or array.dtype != like.dtype:
            raise UserInputError(
                f"{source}: {key} is {array.dtype}{array.shape}, expected {like.dtype}{like.shape}"
            )
        leaves.append(array)
    return jax.tree_util.tree_unflatten(treedef, leaves)


def load_checkpoint(path, template) -> tuple[object, dict]:
    arrays, meta = read_checkpoint(path)
    return restore_tree(arrays, template, str(path)), meta
