"""Train / validation / test splits by episode: overlapping windows of one video are
near-duplicates, so a video's rows must all land on the same side."""

import sys

import numpy as np

from jaxclip.errors import UserInputError, option


def split_episodes(episodes: np.ndarray, val: float, test: float, seed: int) -> dict:
    """{"train", "val", "test"}: sorted episode ids; every side with a share gets >= 1."""
    unique = np.unique(episodes)
    wanted = {name: share for name, share in (("val", val), ("test", test)) if share > 0}
    if len(unique) < len(wanted) + 1:
        raise UserInputError(
            f"{len(unique)} episodes cannot make {len(wanted) + 1} splits; every split needs "
            "a whole episode (video) of its own"
        )
    order = np.random.default_rng(seed).permutation(unique)
    sides, start = {}, 0
    for name, share in wanted.items():
        count = max(1, round(share * len(unique)))
        count = min(count, len(unique) - start - (len(wanted) - len(sides)))
        sides[name] = np.sort(order[start : start + count])
        start += count
    sides["train"] = np.sort(order[start:])
    for name in ("val", "test"):
        sides.setdefault(name, np.zeros(0, unique.dtype))
    return {name: [int(e) for e in ids] for name, ids in sides.items()}


def check_shares(rows: dict[str, int], asked: dict[str, float], tolerance: float) -> str:
    """One line with each side's rows and share; raises UserInputError if a side with a share
    got no rows, or its share of the rows is off the asked one by more than ``tolerance``."""
    total = sum(rows.values())
    line = ", ".join(
        f"{name} {rows[name]} rows ({rows[name] / total:.0%}, asked {asked[name]:.0%})"
        for name in asked
    )
    for name, share in asked.items():
        if share > 0 and rows[name] == 0:
            raise UserInputError(f"split: {name} would be empty ({line})")
        if abs(rows[name] / total - share) > tolerance:
            raise UserInputError(
                f"split: {name} would get {rows[name] / total:.0%} of the rows, not "
                f"{share:.0%} within {option('tolerance')} {tolerance:g} ({line}); whole episodes "
                f"are too coarse here: add episodes, change {option('val')}/{option('test')} or "
                f"widen {option('tolerance')}"
            )
    return line


def content_of_rows(data_path, episodes: np.ndarray) -> np.ndarray:
    """Each row's content group: its episode, or for a ``build-dataset`` DS/ the first episode
    with the same content hash, so that copies of a video stay on one side (a DS/ built
    before duplicates were left out can hold both)."""
    from jaxclip.data.dataset_dir import content_groups, is_dataset_dir, read_manifest

    if not is_dataset_dir(data_path):
        return episodes
    groups = content_groups(read_manifest(data_path))
    copies = sorted({e for e, first in groups.items() if e != first})
    present = [e for e in copies if e in set(np.unique(episodes).tolist())]
    if present:
        print(
            f"warning: {data_path}: episodes {', '.join(map(str, present))} repeat the content "
            "of earlier episodes; each copy stays on its original's side",
            file=sys.stderr,
        )
    lookup = np.vectorize(lambda episode: groups.get(int(episode), int(episode)), otypes=[np.int64])
    return lookup(episodes) if episodes.size else episodes
