"""The Audio-Video CLIP train step and evaluation, built on the generic epoch scan."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxclip.clip.config import ClipConfig
from jaxclip.clip.loss import symmetric_infonce_loss
from jaxclip.clip.model import apply_clip, embed_audio, embed_video, init_clip
from jaxclip.errors import UserInputError
from jaxclip.nn.optim import after_every_gradient, apply_updates, make_optimizer
from jaxclip.nn.retrieval import bidirectional_retrieval
from jaxclip.train.chunked import apply_in_chunks, mean_over_batches
from jaxclip.train.config import TrainConfig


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


def clip_train_step(
    state: dict,
    batch: dict,
    key,
    *,
    config: ClipConfig,
    optimizer,
    optimizer_steps: int = 1,
    mask=None,
    precision: str = "float32",
    traced: dict | None = None,
) -> tuple:
    """AdamW on the symmetric InfoNCE loss; BatchNorm uses batch statistics.

    ``optimizer_steps`` > 1 applies the optimizer that many times to the same gradients, as
    the released training script does (``--recipe original``). ``mask`` (B,) marks the real
    rows of a padded partial batch; None (every full batch) leaves the step as it always was.
    ``precision`` is what the matmuls read (``TrainConfig.precision``); the loss, the logit
    scale, BatchNorm and the optimizer stay float32 either way.
    ``traced``: ``lr_multiplier``, ``leaky_slope`` and ``clamp_logit_scale`` as a program's
    traced inputs (``jaxclip.clip.run.CLIP_SETTINGS``), read in place of ``config``'s values
    (other keys are the optimizer's); None reads the config.
    ``key`` is unused (the CLIP step is deterministic) but keeps the generic step signature.
    """
    del key
    traced = traced or {}
    mapping_inputs = {
        name: traced[name] for name in ("lr_multiplier", "leaky_slope") if name in traced
    }
    clamp = traced.get("clamp_logit_scale", config.clamp_logit_scale)

    def loss_fn(params):
        audio, video, model_state = apply_clip(
            params,
            state["model_state"],
            batch["audio"],
            batch["video"],
            config,
            train=True,
            mask=mask,
            precision=precision,
            mapping_inputs=mapping_inputs,
        )
        loss, metrics = symmetric_infonce_loss(audio, video, params["logit_scale"], mask)
        return loss, (metrics, model_state)

    grads, (metrics, model_state) = jax.grad(loss_fn, has_aux=True)(state["params"])
    if precision == "float32":
        # Its backward reads the live weights, which the update then overwrites in place: without
        # the ordering XLA copies each weight every step. bf16 products read bf16 copies instead.
        grads = after_every_gradient(grads)
    params, opt_state = state["params"], state["opt_state"]
    for _ in range(optimizer_steps):
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = apply_updates(params, updates)
    # A select rather than a Python ``if``, so a sweep can pass the flag as a traced array; a
    # constant flag folds away.
    clamped = jnp.minimum(params["logit_scale"], config.max_logit_scale)
    params = {
        **params,
        "logit_scale": jnp.where(clamp, clamped, params["logit_scale"]),
    }
    new_state = {**state, "params": params, "model_state": model_state, "opt_state": opt_state}
    return new_state, metrics


# torch's BatchNorm1d refuses to train on one row, so the original would stop on a 1-row tail.
MIN_PARTIAL_CLIP_ROWS = 2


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
    bad = int(np.sum(~np.isfinite(both).all(axis=1)))
    if bad:
        raise UserInputError(
            f"{bad} of {both.shape[0]} rows have non-finite embeddings after projection: the "
            "inputs are too large for the network (or the checkpoint diverged)"
        )
    split = config.audio.out_dim
    return both[:, :split], both[:, split:]


@jax.jit
def _batch_loss(audio, video, logit_scale):
    return symmetric_infonce_loss(audio, video, logit_scale)


def batched_loss(audio, video, logit_scale, batch_size: int) -> float:
    """Mean InfoNCE over consecutive batches in order, the trailing partial one included."""
    return mean_over_batches(
        lambda batch, _: _batch_loss(batch["audio"], batch["video"], logit_scale)[0],
        {"audio": audio, "video": video},
        batch_size,
    )


ORIGINAL_TEST_SIZE, ORIGINAL_TEST_DRAWS = 1200, 10


def original_test_metrics(audio, video, logit_scale, *, seed=0) -> dict:
    """The original's evaluation (train_avclip.py ``evaluate``): 10 draws of 1200 rows *with
    replacement*; the mean symmetric InfoNCE (``loss_1200``) and top-1 accuracies
    (``top1_1200_a2v`` / ``_v2a``) over the draws. A duplicate drawn before the match takes
    the argmax, so duplicates count as misses, as there.

    ``seed``: anything ``np.random.default_rng`` takes; the original drew from the global RNG.
    """
    rng = np.random.default_rng(seed)
    results = {"loss": [], "a2v": [], "v2a": []}
    for _ in range(ORIGINAL_TEST_DRAWS):
        rows = rng.integers(0, audio.shape[0], ORIGINAL_TEST_SIZE)
        loss, metrics = _batch_loss(audio[rows], video[rows], logit_scale)
        results["loss"].append(float(loss))
        results["a2v"].append(float(metrics["acc_a2v"]))
        results["v2a"].append(float(metrics["acc_v2a"]))
    size = ORIGINAL_TEST_SIZE
    return {
        f"loss_{size}": float(np.mean(results["loss"])),
        f"top1_{size}_a2v": float(np.mean(results["a2v"])),
        f"top1_{size}_v2a": float(np.mean(results["v2a"])),
    }


def evaluate_clip(state: dict, data: dict, config: ClipConfig, batch_size: int) -> dict:
    """Every eval-clip metric: full-set retrieval, the original's 1200-row test, loss and n."""
    audio, video = embed_dataset(state, data, config)
    logit_scale = state["params"]["logit_scale"]
    return {
        **bidirectional_retrieval(audio, video),
        **original_test_metrics(audio, video, logit_scale),
        "loss": batched_loss(audio, video, logit_scale, batch_size),
        "n": int(audio.shape[0]),
    }


def validation_metrics(
    state: dict, data: dict, config: ClipConfig, batch_size: int, seed=0
) -> dict:
    """Per-epoch validation, prefixed ``val_``: full-set retrieval and loss, and the
    original's 1200-row test (``seed`` draws its rows; runs pass their seed and the epoch)."""
    audio, video = embed_dataset(state, data, config)
    logit_scale = state["params"]["logit_scale"]
    metrics = {
        **bidirectional_retrieval(audio, video),
        **original_test_metrics(audio, video, logit_scale, seed=seed),
        "loss": batched_loss(audio, video, logit_scale, batch_size),
    }
    return {f"val_{key}": value for key, value in metrics.items()}
