"""A small AV-CLIP group's compiled epoch in any layout of ``jaxclip.train.trials``, for the sweep
tests (in process, and in subprocesses that have several CPU devices)."""

import re

import jax
import jax.numpy as jnp
import numpy as np

from experiments.sweep.kinds import group_body, group_inputs
from jaxclip.clip.run import CLIP_SETTINGS
from jaxclip.data.synth import synthesize
from jaxclip.train.trials import group_epoch_fn, trial_mesh

LEARNING_RATES = (1e-3, 3e-3, 2e-3, 5e-4)


def small_trials(count: int) -> list[dict]:
    small = {**CLIP_SETTINGS.default_values(), "batch_size": 32, "hidden_dim": 16, "num_layers": 3}
    return [{**small, "lr": lr} for lr in LEARNING_RATES[:count]]


def compiled_group(side_by_side: bool, devices, trials: int = 2):
    """``(compiled epoch, (states, hyper, limits, data))`` of ``trials`` small configs whose
    trial axis is split over ``devices``."""
    settings, mesh = small_trials(trials), trial_mesh(devices)
    data = {k: v for k, v in synthesize(64, seed=0).items() if k in ("audio", "video")}
    inputs = group_inputs("clip", settings, data, mesh, limit=5)
    body = group_epoch_fn(group_body("clip", settings[0]), side_by_side=side_by_side, mesh=mesh)
    states, hyper, limits, data = inputs
    return jax.jit(body).lower(states, hyper, limits, jnp.int32(1), data).compile(), inputs


def trained_group(side_by_side: bool, devices, trials: int = 2, epochs: int = 2):
    """The stacked states after ``epochs`` epochs of ``compiled_group``."""
    compiled, (states, hyper, limits, data) = compiled_group(side_by_side, devices, trials)
    for epoch in range(1, epochs + 1):
        states, _ = compiled(states, hyper, limits, jnp.int32(epoch), data)
    return states


BATCHED_DOT = re.compile(r" dot\([^\n]*lhs_batch_dims=\{0\}")


def _relative_error(tree, reference) -> float:
    pairs = zip(jax.tree.leaves(tree), jax.tree.leaves(reference), strict=True)
    return max(
        float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / max(np.linalg.norm(b), 1e-30))
        for a, b in pairs
    )


def report_layouts_over_two_devices() -> dict:
    """Both layouts of a 4-trial group over the first two devices against one device's side
    by side: parameter error, trials per shard, devices used, and whether a product is
    batched over trials."""
    two, one = jax.devices()[:2], jax.devices()[:1]
    reference = trained_group(True, one, trials=4)["params"]
    report = {}
    for layout, side_by_side in (("vmapped", False), ("side by side", True)):
        params = trained_group(side_by_side, two, trials=4)["params"]
        shards = jax.tree.leaves(params)[0].addressable_shards
        report[layout] = {
            "error": _relative_error(params, reference),
            "shard_trials": sorted({shard.data.shape[0] for shard in shards}),
            "devices": len({shard.device for shard in shards}),
            "batched_dot": bool(
                BATCHED_DOT.search(compiled_group(side_by_side, two, trials=4)[0].as_text())
            ),
        }
    return report
