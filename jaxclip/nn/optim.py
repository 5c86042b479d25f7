"""A hand-rolled optimizer in optax's style: transforms are ``(init, update)`` pairs.

``update(grads, state, params) -> (updates, state)``; params live outside the optimizer state,
and ``apply_updates(params, updates)`` adds the updates. AdamW is a chain of three small
transforms, each testable alone: scale_by_adam, add_decayed_weights, scale_by_learning_rate.
"""

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

Schedule = Callable[[jax.Array], jax.Array]


class GradientTransformation(NamedTuple):
    init: Callable[[Any], Any]
    update: Callable[[Any, Any, Any], tuple[Any, Any]]


class EmptyState(NamedTuple):
    pass


class ScaleByAdamState(NamedTuple):
    count: jax.Array  # () int32, the number of updates taken so far.
    mu: Any  # First moments, a pytree like params.
    nu: Any  # Second moments, a pytree like params.


class ScaleByScheduleState(NamedTuple):
    count: jax.Array  # () int32, the step the schedule is evaluated at.


def constant_schedule(value: float) -> Schedule:
    """``step -> value``; values may be traced arrays, so sweeps can vmap over them."""
    return lambda step: jnp.asarray(value, jnp.float32)


def _log(value):
    return math.log(value) if isinstance(value, int | float) else jnp.log(value)


def scale_by_adam(b1=0.9, b2=0.999, eps=1e-8) -> GradientTransformation:
    """Adam's direction with torch's bias correction: ``m / (sqrt(v)/sqrt(bc2) + eps) / bc1``."""

    def init(params):
        # Two separate trees: sharing one would alias buffers that jit later donates.
        mu = jax.tree.map(jnp.zeros_like, params)
        nu = jax.tree.map(jnp.zeros_like, params)
        return ScaleByAdamState(jnp.zeros((), jnp.int32), mu, nu)

    def update(grads, state, params=None):
        count = state.count + 1
        # torch's lerp form, m + (1 - b1)(g - m), rounds like torch.
        mu = jax.tree.map(lambda m, g: m + (1 - b1) * (g - m), state.mu, grads)
        nu = jax.tree.map(lambda v, g: b2 * v + (1 - b2) * jnp.square(g), state.nu, grads)
        step = count.astype(jnp.float32)
        # 1 - b**t as -expm1(t log b), with log b taken in double: in float32, 1 - 0.999 alone
        # is off by 1e-5 relative. torch computes these corrections in double too. (So runs
        # and sweeps keep b1 and b2 constants; a traced b would have its log taken in float32.)
        bias_correction1 = -jnp.expm1(step * _log(b1))
        bias_correction2_sqrt = jnp.sqrt(-jnp.expm1(step * _log(b2)))
        updates = jax.tree.map(
            lambda m, v: m / (jnp.sqrt(v) / bias_correction2_sqrt + eps) / bias_correction1,
            mu,
            nu,
        )
        return updates, ScaleByAdamState(count, mu, nu)

    return GradientTransformation(init, update)


def add_decayed_weights(weight_decay: float, mask=None) -> GradientTransformation:
    """Adds ``weight_decay * p``; after the lr scale this is torch's ``p -= lr * wd * p``.

    Args:
        weight_decay: the decay coefficient (0.01 in torch and the original).
        mask: None (decay everything, as the original does), a pytree of bools like params,
            or a callable ``params -> that pytree``.
    """

    def init(params):
        return EmptyState()

    def update(grads, state, params):
        leaf_mask = mask(params) if callable(mask) else mask
        if leaf_mask is None:
            return jax.tree.map(lambda g, p: g + weight_decay * p, grads, params), state
        updates = jax.tree.map(
            lambda g, p, keep: g + weight_decay * p if keep else g, grads, params, leaf_mask
        )
        return updates, state

    return GradientTransformation(init, update)


def scale_by_learning_rate(learning_rate: float | Schedule) -> GradientTransformation:
    """Multiplies by ``-lr(step)``; a float is a constant schedule."""
    schedule = learning_rate if callable(learning_rate) else constant_schedule(learning_rate)

    def init(params):
        return ScaleByScheduleState(jnp.zeros((), jnp.int32))

    def update(grads, state, params=None):
        lr = schedule(state.count)
        updates = jax.tree.map(lambda g: -lr * g, grads)
        return updates, ScaleByScheduleState(state.count + 1)

    return GradientTransformation(init, update)


def chain(*transforms: GradientTransformation) -> GradientTransformation:
    """Applies transforms in order; the state is a tuple of their states."""

    def init(params):
        return tuple(t.init(params) for t in transforms)

    def update(grads, state, params=None):
        new_states = []
        for transform, sub_state in zip(transforms, state, strict=True):
            grads, sub_state = transform.update(grads, sub_state, params)
            new_states.append(sub_state)
        return grads, tuple(new_states)

    return GradientTransformation(init, update)


def adamw(
    learning_rate: float | Schedule,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    weight_decay: float = 0.01,
    mask=None,
) -> GradientTransformation:
    """torch.optim.AdamW: decoupled decay ``p -= lr*wd*p`` plus the Adam step."""
    return chain(
        scale_by_adam(b1, b2, eps),
        add_decayed_weights(weight_decay, mask),
        scale_by_learning_rate(learning_rate),
    )


def after_every_gradient(grads):
    """``grads``, equal in value, with each leaf made to depend on every other leaf.

    Why: a step inside a ``lax.scan`` updates the loop-carried weights in place, while the
    backward pass still reads them (``dx = g @ W``). Nothing in the data flow orders the
    input-gradient product of one layer before the update of that layer's weight, so XLA's
    copy insertion copies every such weight at the start of each step. Tying all leaves to
    one scalar computed from all of them puts every update after the whole backward pass, and
    the copies go away (20 weight copies a step in the float32 AV-CLIP, 80 MB).

    Each leaf is multiplied by ``1 + sum of min(|first element|, 0) over the leaves``, which
    is exactly 1 for finite or infinite gradients, so the values (signed zeros included) are
    unchanged; a NaN first element makes every leaf NaN, as the NaN loss of the next step
    would (a NaN elsewhere stays where it is, as before).
    """
    leaves = [leaf for leaf in jax.tree.leaves(grads) if leaf.size]
    one = 1.0 + sum(jnp.minimum(jnp.abs(leaf.reshape(-1)[0]), 0.0) for leaf in leaves)
    return jax.tree.map(lambda leaf: leaf * jnp.asarray(one, leaf.dtype), grads)


def apply_updates(params, updates):
    """``params + updates`` leaf by leaf, keeping each leaf's dtype."""
    return jax.tree.map(lambda p, u: (p + u).astype(p.dtype), params, updates)


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with torch semantics; the original's hyperparameters are the defaults."""

    learning_rate: float = 1e-3  # No schedule in the original.
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.01  # Decoupled, applied to every parameter as torch does.


def make_optimizer(optim: OptimConfig, hyper: dict | None = None):
    """AdamW of ``optim``. ``hyper``: a program's inputs ``lr`` and ``weight_decay`` (traced
    scalars, one per trial of a sweep), read in place of ``optim``'s values, so a config never
    holds a traced value; b1, b2 and eps stay the config's constants (see ``scale_by_adam``)."""
    hyper = hyper or {}
    return adamw(
        hyper.get("lr", optim.learning_rate),
        optim.b1,
        optim.b2,
        optim.eps,
        hyper.get("weight_decay", optim.weight_decay),
    )
