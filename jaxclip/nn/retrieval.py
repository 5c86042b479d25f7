"""Full-set retrieval metrics, computed in chunks so N x N similarities are never held."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxclip.nn.mapping import l2_normalize


@functools.partial(jax.jit, static_argnames="chunk_size")
def _ranks_of_true_keys(queries, keys, chunk_size: int):
    num_rows = queries.shape[0]
    num_chunks = -(-num_rows // chunk_size)
    padded = jnp.pad(queries, ((0, num_chunks * chunk_size - num_rows), (0, 0)))

    def one_chunk(chunk_index):
        start = chunk_index * chunk_size
        chunk = jax.lax.dynamic_slice_in_dim(padded, start, chunk_size)
        similarities = jnp.dot(chunk, keys.T)  # (chunk, N)
        rows = jnp.arange(chunk_size)
        # The true score is read out of the same matmul, so the match ties with itself exactly
        # and counts once. Every other key scoring >= the match counts against the query:
        # rank = 1 + #{j != i : s_j >= s_i}. Identical rows thus rank at chance, not first.
        true_index = jnp.minimum(start + rows, num_rows - 1)
        true_scores = similarities[rows, true_index]
        return jnp.sum(similarities >= true_scores[:, None], axis=1)

    ranks = jax.lax.map(one_chunk, jnp.arange(num_chunks))
    return ranks.reshape(-1)[:num_rows]


def retrieval_ranks(queries, keys, chunk_size: int = 512) -> np.ndarray:
    """1-based rank of key i among all keys for query i, by cosine similarity.

    Args:
        queries: (N, D) embeddings, unnormalised.
        keys: (N, D) embeddings; row i is the match of query i.
        chunk_size: query rows per similarity block; memory is chunk_size x N floats.

    Ties count against the query: the rank is 1 + the number of other keys scoring at least
    as high as the match.
    """
    queries, keys = l2_normalize(jnp.asarray(queries)), l2_normalize(jnp.asarray(keys))
    chunk_size = min(chunk_size, queries.shape[0])
    return np.asarray(_ranks_of_true_keys(queries, keys, chunk_size))


def rank_metrics(ranks: np.ndarray, prefix: str) -> dict:
    """R@1/5/10 and median/mean rank under ``prefix`` (``a2v`` / ``v2a``)."""
    return {
        f"{prefix}_r1": float(np.mean(ranks <= 1)),
        f"{prefix}_r5": float(np.mean(ranks <= 5)),
        f"{prefix}_r10": float(np.mean(ranks <= 10)),
        f"{prefix}_median_rank": float(np.median(ranks)),
        f"{prefix}_mean_rank": float(np.mean(ranks)),
    }


def bidirectional_retrieval(audio, video, chunk_size: int = 512) -> dict:
    """``a2v_*``: audio queries over all videos; ``v2a_*``: video queries over all audio."""
    return {
        **rank_metrics(retrieval_ranks(audio, video, chunk_size), "a2v"),
        **rank_metrics(retrieval_ranks(video, audio, chunk_size), "v2a"),
    }
