"""Properties over inputs that fixtures cannot enumerate, drawn by Hypothesis: window grids,
split shares, retrieval ranks with ties and chunked evaluation. Every oracle is a brute-force
computation written here. The examples are bounded and derandomized (tests/conftest.py), so
a run in CI is the same run every time."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from jaxclip.data.split import check_shares, split_episodes
from jaxclip.errors import UserInputError
from jaxclip.nn.retrieval import rank_metrics, retrieval_ranks
from jaxclip.train.chunked import apply_in_chunks, mean_over_batches
from policy_bridge.media.timeline import StreamSpan
from policy_bridge.media.windows import WINDOW_SECONDS, paired_window_starts

# Times on a 10 ms grid, as containers store them, so that windows start exactly on a
# stream's start, end exactly at its end and exactly abut holes, not just near them.
centis = st.integers(0, 900).map(lambda c: c / 100)


@st.composite
def spans(draw):
    start = draw(centis)
    end = start + draw(st.integers(0, 600)) / 100
    cuts = sorted(draw(st.lists(st.integers(0, 600), max_size=6)))
    holes = []
    for a, b in zip(cuts[::2], cuts[1::2], strict=False):
        if a < b:
            holes.append((start + a / 100, start + b / 100))
    return StreamSpan(start, end, tuple(holes))


@given(
    audio=spans(),
    video=spans(),
    skip=st.sampled_from([0.0, 0.5, 1.0, 2.0]),
    overlap=st.sampled_from([0.0, 0.5, 0.75, 0.9]),
)
def test_kept_windows_lie_inside_both_streams_and_touch_no_hole(audio, video, skip, overlap):
    kept, dropped = paired_window_starts((audio, video), skip, overlap)
    hop = WINDOW_SECONDS * (1 - overlap)
    grid = [skip + hop * k for k in range(int(30 / hop))]  # Past every stream's end.

    def inside(start, span):
        return span.start_s - 1e-6 <= start and start + WINDOW_SECONDS <= span.end_s + 1e-6

    def touches_hole(start, span):
        return any(start < b and start + WINDOW_SECONDS > a for a, b in span.holes)

    both = [s for s in grid if inside(s, audio) and inside(s, video)]
    holed = [s for s in both if touches_hole(s, audio) or touches_hole(s, video)]
    np.testing.assert_allclose(kept, [s for s in both if s not in holed], atol=1e-9)
    np.testing.assert_allclose(dropped, holed, atol=1e-9)
    assert sorted([*kept, *dropped]) == pytest.approx(both, abs=1e-9)  # Nothing else left out.


@given(
    episodes=st.integers(2, 60),
    val=st.sampled_from([0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 1 / 3]),
    test=st.sampled_from([0.0, 0.05, 0.1, 0.2]),
    seed=st.integers(0, 2**32),
)
def test_split_sides_take_the_nearest_whole_number_of_episodes(episodes, val, test, seed):
    ids = np.repeat(np.arange(episodes) * 3 + 7, 4)  # Ids need not be 0..n-1; rows repeat.
    asked = {name: share for name, share in (("val", val), ("test", test)) if share > 0}
    wanted = {name: max(1, int(np.floor(share * episodes + 0.5))) for name, share in asked.items()}
    # Shares whose exact product is a half (a tie) may round either way; elsewhere the nearest.
    assume(all(abs(share * episodes % 1 - 0.5) > 1e-9 for share in asked.values()))
    assume(sum(wanted.values()) <= episodes - 1)  # Room for a train side without clipping.
    sides = split_episodes(ids, val, test, seed)
    assert sorted(sides["train"] + sides["val"] + sides["test"]) == sorted(set(ids.tolist()))
    for name in ("val", "test"):
        assert len(sides[name]) == wanted.get(name, 0), (name, sides)
    assert len(sides["train"]) == episodes - sum(wanted.values()) >= 1


@given(
    sizes=st.lists(st.integers(1, 50), min_size=3, max_size=12),
    picks=st.data(),
    tolerance=st.sampled_from([0.02, 0.05, 0.1, 0.3]),
)
def test_check_shares_refuses_exactly_the_sides_off_their_share(sizes, picks, tolerance):
    sides = picks.draw(st.lists(st.sampled_from(["train", "val", "test"]), min_size=len(sizes),
                                max_size=len(sizes)))  # fmt: skip
    rows = {name: sum(s for s, side in zip(sizes, sides, strict=True) if side == name)
            for name in ("train", "val", "test")}  # fmt: skip
    asked = {"train": 0.8, "val": 0.1, "test": 0.1}
    total = sum(sizes)
    off = any(
        (share > 0 and rows[name] == 0) or abs(rows[name] / total - share) > tolerance
        for name, share in asked.items()
    )
    if off:
        with pytest.raises(UserInputError):
            check_shares(rows, asked, tolerance)
    else:
        line = check_shares(rows, asked, tolerance)
        assert f"val {rows['val']} rows ({rows['val'] / total:.0%}, asked 10%)" in line


@st.composite
def tied_pairs(draw):
    """(queries, keys) whose rows point along a few axes with positive lengths: every cosine
    is exactly 0 or 1, so ties are exact in any float arithmetic."""
    rows = draw(st.integers(1, 40))
    axes = draw(st.integers(1, 4))
    direction = st.integers(0, axes - 1)
    query_axes = draw(st.lists(direction, min_size=rows, max_size=rows))
    key_axes = draw(st.lists(direction, min_size=rows, max_size=rows))
    lengths = draw(st.lists(st.integers(1, 9), min_size=2 * rows, max_size=2 * rows))
    queries = np.zeros((rows, 8), np.float32)
    keys = np.zeros((rows, 8), np.float32)
    queries[np.arange(rows), query_axes] = lengths[:rows]
    keys[np.arange(rows), key_axes] = lengths[rows:]
    return queries, keys


def brute_force_ranks(queries, keys) -> np.ndarray:
    """1 + the keys other than the match whose cosine is at least the match's: a tie counts
    against the query."""
    q = queries / np.linalg.norm(queries, axis=1, keepdims=True)
    k = keys / np.linalg.norm(keys, axis=1, keepdims=True)
    cosines = np.round(q.astype(np.float64) @ k.T.astype(np.float64), 6)
    return np.array(
        [
            1 + sum(cosines[i, j] >= cosines[i, i] for j in range(len(k)) if j != i)
            for i in range(len(q))
        ]  # fmt: skip
    )


@given(pair=tied_pairs(), chunk=st.integers(1, 16))
def test_ranks_with_ties_equal_a_brute_force_rank(pair, chunk):
    queries, keys = pair
    ranks = retrieval_ranks(queries, keys, chunk_size=chunk)
    expected = brute_force_ranks(queries, keys)
    np.testing.assert_array_equal(ranks, expected)
    metrics = rank_metrics(ranks, "a2v")
    for k in (1, 5, 10):
        assert metrics[f"a2v_r{k}"] == sum(r <= k for r in expected) / len(expected)
    assert metrics["a2v_median_rank"] == float(np.median(expected))
    assert metrics["a2v_mean_rank"] == pytest.approx(sum(expected) / len(expected))


@jax.jit
def _row_features(x, y):
    return jnp.concatenate([2 * x + 1, jnp.sum(y, axis=1, keepdims=True)], axis=1)


@given(chunk=st.integers(1, 9), extra=st.integers(-2, 2), chunks=st.integers(1, 3))
def test_chunked_evaluation_covers_every_row_around_the_chunk_boundary(chunk, extra, chunks):
    rows = max(1, chunks * chunk + extra)
    x = np.arange(rows * 2, dtype=np.float32).reshape(rows, 2)
    y = np.ones((rows, 3), np.float32) * np.arange(rows, dtype=np.float32)[:, None]
    out = apply_in_chunks(_row_features, x, y, chunk_size=chunk)
    expected = np.array([[2 * a + 1, 2 * b + 1, 3 * i] for i, (a, b) in enumerate(x)])
    np.testing.assert_array_equal(out, expected)
    alone = apply_in_chunks(jax.jit(lambda a: a * 3), x, chunk_size=chunk)  # One array.
    np.testing.assert_array_equal(alone, x * 3)


@given(rows=st.integers(1, 40), batch=st.integers(1, 12))
def test_mean_over_batches_averages_each_batch_the_partial_one_included(rows, batch):
    values = np.arange(rows, dtype=np.float32) ** 2
    seen = []

    def batch_mean(part, index):
        seen.append(index)
        return {"mean": jnp.mean(part["v"]), "rows": jnp.float32(part["v"].shape[0])}

    scalar = mean_over_batches(lambda part, _: jnp.sum(part["v"]), {"v": values}, batch)
    sums = [float(np.sum(values[b : b + batch])) for b in range(0, rows, batch)]
    assert scalar == pytest.approx(sum(sums) / len(sums), rel=1e-6)
    result = mean_over_batches(batch_mean, {"v": values}, batch)
    bounds = list(range(0, rows, batch))
    means = [float(np.mean(values[b : b + batch])) for b in bounds]
    assert seen == list(range(len(bounds)))
    assert result["mean"] == pytest.approx(sum(means) / len(means), rel=1e-6)
    assert result["rows"] == pytest.approx(rows / len(bounds))
