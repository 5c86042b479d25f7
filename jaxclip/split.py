"""Train / validation / test splits by episode: overlapping windows of one video are
near-duplicates, so a video's rows must all land on the same side."""

import numpy as np

from jaxclip.errors import UserInputError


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


def rows_of(arrays: dict, episodes: list[int]) -> dict:
    keep = np.isin(arrays["episode"], episodes)
    return {key: value[keep] for key, value in arrays.items()}
