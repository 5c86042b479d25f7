import numpy as np

from jaxclip.nn.retrieval import bidirectional_retrieval, retrieval_ranks


def naive_ranks(queries, keys):
    q = queries / np.linalg.norm(queries, axis=1, keepdims=True)
    k = keys / np.linalg.norm(keys, axis=1, keepdims=True)
    similarities = q @ k.T
    return np.array([1 + np.sum(row > row[i]) for i, row in enumerate(similarities)])


def test_chunked_ranks_match_naive_ranks_with_ragged_last_chunk():
    rng = np.random.default_rng(0)
    audio = rng.normal(size=(103, 16)).astype(np.float32)
    video = (audio + rng.normal(0, 1.0, size=audio.shape)).astype(np.float32)
    np.testing.assert_array_equal(
        retrieval_ranks(audio, video, chunk_size=16), naive_ranks(audio, video)
    )


def test_perfect_pairs_rank_first():
    keys = np.eye(20, dtype=np.float32) + 0.01
    metrics = bidirectional_retrieval(keys * 2, keys, chunk_size=7)
    assert metrics["a2v_r1"] == 1.0 and metrics["v2a_median_rank"] == 1.0
    assert metrics["a2v_mean_rank"] == 1.0


def test_rank_metrics_of_known_ranks():
    rng = np.random.default_rng(1)
    audio = rng.normal(size=(50, 8)).astype(np.float32)
    video = rng.normal(size=(50, 8)).astype(np.float32)
    ranks = naive_ranks(audio, video)
    metrics = bidirectional_retrieval(audio, video, chunk_size=9)
    assert metrics["a2v_r5"] == np.mean(ranks <= 5)
    assert metrics["a2v_median_rank"] == np.median(ranks)
