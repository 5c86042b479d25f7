"""The Audio-Video CLIP train step and evaluation, built on the generic epoch scan."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxclip.chunked import apply_in_chunks, mean_over_batches
from jaxclip.config import ClipConfig, OptimConfig, TrainConfig
from jaxclip.loss import symmetric_infonce_loss
from jaxclip.model import apply_clip, embed_audio, embed_video, init_clip
from jaxclip.optim import adamw, apply_updates
from jaxclip.retrieval import bidirectional_retrieval


def make_optimizer(optim: OptimConfig):
    return adamw(optim.learning_rate, optim.b1, optim.b2, optim.eps, optim.weight_decay)


def init_clip_train_state(config: ClipConfig, train_config: TrainConfig) -> dict:
    """``{params, model_state, opt_state, key, epoch}``: everything a checkpoint holds."""
    init_key, run_key = jax.random.split(jax.random.PRNGKey(train_config.seed))
    params, model_state = init_clip(init_key, config)
    return {
        "params": params,
        "model_state": model_state,
        "opt_state": make_optimizer(train_config.optim).init(params),
        "key": run_key,
        "epoch": jnp.zeros((), jnp.int32),
    }


def clip_train_step(state: dict, batch: dict, key, *, config: ClipConfig, optimizer) -> tuple:
    """One AdamW step on the symmetric InfoNCE loss; BatchNorm uses batch statistics.

    ``key`` is unused (the CLIP step is deterministic) but keeps the generic step signature.
    """
    del key

    def loss_fn(params):
        audio, video, model_state = apply_clip(
            params, state["model_state"], batch["audio"], batch["video"], config, train=True
        )
        loss, metrics = symmetric_infonce_loss(audio, video, params["logit_scale"])
        return loss, (metrics, model_state)

    grads, (metrics, model_state) = jax.grad(loss_fn, has_aux=True)(state["params"])
    updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
    params = apply_updates(state["params"], updates)
    if config.clamp_logit_scale:
        params = {
            **params,
            "logit_scale": jnp.minimum(params["logit_scale"], config.max_logit_scale),
        }
    new_state = {**state, "params": params, "model_state": model_state, "opt_state": opt_state}
    return new_state, metrics


def bind_clip_step(config: ClipConfig, train_config: TrainConfig):
    return functools.partial(
        clip_train_step, config=config, optimizer=make_optimizer(train_config.optim)
    )


@functools.partial(jax.jit, static_argnames="config")
def _embed_pair(params, model_state, audio, video, config):
    return jnp.concatenate(
        [
            embed_audio(params, model_state, audio, config),
            embed_video(params, model_state, video, config),
        ],
        axis=1,
    )


def embed_dataset(state: dict, data: dict, config: ClipConfig) -> tuple[np.ndarray, np.ndarray]:
    """Eval-mode, unnormalised (N, 512) audio and video embeddings of a whole dataset."""
    both = apply_in_chunks(
        lambda a, v: _embed_pair(state["params"], state["model_state"], a, v, config),
        data["audio"],
        data["video"],
    )
    split = config.audio.out_dim
    return both[:, :split], both[:, split:]


@jax.jit
def _batch_loss(audio, video, logit_scale):
    return symmetric_infonce_loss(audio, video, logit_scale)


def batched_loss(audio, video, logit_scale, batch_size: int) -> float:
    """The original's test loss: the mean InfoNCE over consecutive full batches in order."""
    return mean_over_batches(
        lambda batch: _batch_loss(batch["audio"], batch["video"], logit_scale)[0],
        {"audio": audio, "video": video},
        batch_size,
    )


def top1_random_subsets(audio, video, logit_scale, *, size=1200, draws=10, seed=0) -> dict:
    """The original's metric: top-1 accuracy on ``size`` rows drawn with replacement, averaged
    over ``draws`` draws. Duplicate draws make a copy of the match count as a miss, as there."""
    rng = np.random.default_rng(seed)
    results = {"a2v": [], "v2a": []}
    for _ in range(draws):
        rows = rng.integers(0, audio.shape[0], size)
        _, metrics = _batch_loss(audio[rows], video[rows], logit_scale)
        results["a2v"].append(float(metrics["acc_a2v"]))
        results["v2a"].append(float(metrics["acc_v2a"]))
    return {f"top1_{size}_{d}": float(np.mean(v)) for d, v in results.items()}


def evaluate_clip(state: dict, data: dict, config: ClipConfig, batch_size: int) -> dict:
    """Every eval-clip metric: full-set retrieval, the original's top-1@1200, loss and n."""
    audio, video = embed_dataset(state, data, config)
    logit_scale = state["params"]["logit_scale"]
    return {
        **bidirectional_retrieval(audio, video),
        **top1_random_subsets(audio, video, logit_scale),
        "loss": batched_loss(audio, video, logit_scale, batch_size),
        "n": int(audio.shape[0]),
    }


def validation_metrics(state: dict, data: dict, config: ClipConfig, batch_size: int) -> dict:
    """Per-epoch validation: retrieval and loss, prefixed ``val_``."""
    audio, video = embed_dataset(state, data, config)
    logit_scale = state["params"]["logit_scale"]
    metrics = {
        **bidirectional_retrieval(audio, video),
        "loss": batched_loss(audio, video, logit_scale, batch_size),
    }
    return {f"val_{key}": value for key, value in metrics.items()}
