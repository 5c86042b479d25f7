"""Metrics of a prior's predicted goals against the true MineCLIP visual embeddings."""

import functools
import itertools

import jax
import numpy as np

from jaxclip.nn.mapping import l2_normalize
from jaxclip.nn.retrieval import retrieval_ranks
from jaxclip.train.chunked import apply_in_chunks
from prior.model import sample_goal

MODES = ("deterministic", "stochastic")


@functools.partial(jax.jit, static_argnames=("config", "samples"))
def _goals(params, condition, key, config, samples):
    return sample_goal(params, condition, config, key=key, samples=samples)


@functools.partial(jax.jit, static_argnames="config")
def _deterministic_goals(params, condition, config):
    return sample_goal(params, condition, config)


def predict_goals(
    params, condition: np.ndarray, config, *, mode="deterministic", samples=1, seed=0
) -> np.ndarray:
    """(N, 512) audio-CLIP embeddings -> (N, 512) float32 visual goals, chunk by chunk.

    Stochastic mode folds the chunk index into the key so every row draws its own z.
    """
    if mode == "deterministic":
        return apply_in_chunks(lambda c: _deterministic_goals(params, c, config), condition)
    base_key = jax.random.PRNGKey(seed)
    chunk_keys = (jax.random.fold_in(base_key, index) for index in itertools.count())
    return apply_in_chunks(
        lambda c: _goals(params, c, next(chunk_keys), config, samples), condition
    )


def _cosines(predicted: np.ndarray, target: np.ndarray) -> np.ndarray:
    return np.sum(np.asarray(l2_normalize(predicted)) * np.asarray(l2_normalize(target)), axis=1)


def goal_metrics(predicted: np.ndarray, target: np.ndarray, prefix: str = "") -> dict:
    """MSE, cosine mean/median and R@1/5/10 of the true embedding among all targets."""
    cosines = _cosines(predicted, target)
    ranks = retrieval_ranks(predicted, target)
    metrics = {
        "mse": float(np.mean(np.square(predicted - target))),
        "cosine_mean": float(np.mean(cosines)),
        "cosine_median": float(np.median(cosines)),
        "r1": float(np.mean(ranks <= 1)),
        "r5": float(np.mean(ranks <= 5)),
        "r10": float(np.mean(ranks <= 10)),
    }
    return {f"{prefix}{key}": value for key, value in metrics.items()}


def nearest_task_centroid_accuracy(predicted, target, task) -> float:
    """Share of predictions whose nearest task centroid (cosine; centroids of the true
    embeddings of each task) is their own task."""
    task = np.asarray(task)
    labels = np.unique(task)
    centroids = np.stack([target[task == label].mean(axis=0) for label in labels])
    similarities = np.asarray(l2_normalize(predicted)) @ np.asarray(l2_normalize(centroids)).T
    return float(np.mean(labels[np.argmax(similarities, axis=1)] == task))


def evaluate_prior(
    params, data: dict, config, train_video_mean, *, mode="deterministic", samples=1, seed=0
) -> dict:
    """Every eval-prior metric, with the mean-embedding baseline beside it."""
    predicted = predict_goals(params, data["audio"], config, mode=mode, samples=samples, seed=seed)
    target = data["video"]
    baseline = np.broadcast_to(np.asarray(train_video_mean, np.float32), target.shape)
    return {
        **goal_metrics(predicted, target),
        **goal_metrics(baseline, target, prefix="baseline_"),
        "task_accuracy": nearest_task_centroid_accuracy(predicted, target, data["task"])
        if "task" in data
        else None,
        "mode": mode,
        "samples": samples if mode == "stochastic" else 0,
        "n": int(target.shape[0]),
    }
