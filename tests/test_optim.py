import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from jaxclip.nn.optim import (
    OptimConfig,
    adamw,
    add_decayed_weights,
    after_every_gradient,
    apply_updates,
    chain,
    constant_schedule,
    make_optimizer,
    scale_by_adam,
    scale_by_learning_rate,
)


def small_params(seed=0):
    rng = np.random.default_rng(seed)
    return {
        "layer": {
            "weights": rng.normal(size=(4, 3)).astype(np.float32),
            "bias": rng.normal(size=(4,)).astype(np.float32),
        },
        "scale": np.float32(2.5),
    }


def quadratic_grads(params, step):
    """Deterministic, step-dependent gradients so the moments see varied inputs."""
    return jax.tree.map(lambda p: 2 * p + np.float32(np.sin(step)), params)


def gradient_sequence(params, steps, seed=1, scale=1.0):
    """Pre-drawn gradients, the same for both optimizers. Param-dependent gradients would
    turn float32 rounding into chaotic drift and test the dynamics instead of the optimizer."""
    rng = np.random.default_rng(seed)
    return [
        jax.tree.map(lambda p: (scale * rng.normal(size=np.shape(p))).astype(np.float32), params)
        for _ in range(steps)
    ]


def run_parity(dtype, torch_dtype, lr, gradient_scale=1.0, optimizer=None, **torch_settings):
    """Our AdamW (``optimizer``, default ``adamw(lr)``) and torch's (``torch_settings`` beside
    ``lr``, default weight decay 0.01) over 100 steps on the same gradients; the worst relative
    error."""
    params = jax.tree.map(lambda p: jnp.asarray(p, dtype), small_params())
    torch_params = [
        torch.nn.Parameter(torch.tensor(np.asarray(p), dtype=torch_dtype))
        for p in jax.tree.leaves(params)
    ]
    settings = {"weight_decay": 0.01, **torch_settings}
    torch_optimizer = torch.optim.AdamW(torch_params, lr=lr, **settings)
    optimizer = optimizer or adamw(lr)
    state = optimizer.init(params)
    update = jax.jit(optimizer.update)
    for grads in gradient_sequence(params, 100, scale=gradient_scale):
        grads = jax.tree.map(lambda g: jnp.asarray(g, dtype), grads)
        updates, state = update(grads, state, params)
        params = apply_updates(params, updates)
        for tensor, grad in zip(torch_params, jax.tree.leaves(grads), strict=True):
            tensor.grad = torch.tensor(np.asarray(grad), dtype=torch_dtype)
        torch_optimizer.step()
    errors = []
    for ours, theirs in zip(jax.tree.leaves(params), torch_params, strict=True):
        theirs = theirs.detach().numpy()
        errors.append(np.linalg.norm(np.asarray(ours) - theirs) / np.linalg.norm(theirs))
    return max(errors)


def test_adamw_matches_torch_over_100_steps_in_float64():
    with jax.enable_x64(True):
        assert run_parity(jnp.float64, torch.float64, lr=1e-2) <= 1e-6


def test_adamw_matches_torch_over_100_steps_in_float32():
    # torch multiplies by its decay factor 1 - lr*wd = 0.99999 rounded to float32 (off by up to
    # 3e-8) and rounds the parameter twice a step; we add -lr*wd*p once. Over 100 steps that
    # float32 rounding alone drifts a few 1e-6 apart, so the exact bound is checked in float64
    # above and float32 gets the rounding allowance.
    assert run_parity(jnp.float32, torch.float32, lr=1e-3) <= 1e-5


def test_adamw_matches_torch_where_gradients_are_as_small_as_eps():
    # |g| ~ 1e-8 = eps: the denominator is sqrt(v_hat) + eps, half of each; eps inside the
    # square root (sqrt(v_hat + eps) ~ 1e-4) would shrink every step ten thousand times.
    with jax.enable_x64(True):
        assert run_parity(jnp.float64, torch.float64, lr=1e-2, gradient_scale=1e-8) <= 1e-6


def test_a_configs_optimizer_is_torchs_adamw_with_a_programs_lr_and_decay_in_its_place():
    config = OptimConfig(learning_rate=0.05, b1=0.8, b2=0.99, eps=1e-3, weight_decay=0.1)
    settings = {"betas": (0.8, 0.99), "eps": 1e-3}  # eps 1e-3 weighs on gradients of about 1.
    with jax.enable_x64(True):
        as_inputs = {"lr": jnp.float64(0.2), "weight_decay": jnp.float64(0.3)}  # A program's.
        cases = [
            (None, 0.05, 0.1),
            ({"lr": 0.2}, 0.2, 0.1),
            ({"weight_decay": 0.3}, 0.05, 0.3),
            (as_inputs, 0.2, 0.3),
        ]
        for hyper, lr, decay in cases:
            optimizer = make_optimizer(config, hyper)
            error = run_parity(
                jnp.float64,
                torch.float64,
                lr,
                1.0,
                optimizer,
                weight_decay=decay,
                **settings,
            )
            assert error <= 1e-6, hyper


def test_scale_by_adams_defaults_are_torchs_adam():
    with jax.enable_x64(True):
        adam = chain(scale_by_adam(), scale_by_learning_rate(1e-2))  # torch: betas .9, .999.
        assert run_parity(jnp.float64, torch.float64, 1e-2, 1.0, adam, weight_decay=0.0) <= 1e-6


def test_adams_betas_may_be_arrays_inside_a_program():
    params = {"w": jnp.array([1.0, -2.0])}
    grads = [{"w": jnp.array([0.5, 0.25])}, {"w": jnp.array([-1.0, 2.0])}]

    def two_steps(b1, b2):
        transform = scale_by_adam(b1, b2)
        state = transform.init(params)
        for g in grads:
            updates, state = transform.update(g, state)
        return updates["w"]

    traced = jax.jit(two_steps)(jnp.float32(0.8), jnp.float32(0.9))
    np.testing.assert_allclose(traced, two_steps(0.8, 0.9), rtol=1e-5)  # float32 logs of b.


def test_a_schedule_is_read_at_each_update_and_a_constant_is_a_float32_array():
    params = {"w": jnp.ones(2)}
    transform = scale_by_learning_rate(lambda step: 0.5 * (step + 1))
    state = transform.init(params)
    assert state.count.dtype == jnp.int32 and int(state.count) == 0
    seen = []
    for _ in range(3):
        updates, state = transform.update({"w": jnp.array([2.0, -4.0])}, state)
        seen.append(np.asarray(updates["w"]).tolist())
    assert seen == [[-1.0, 2.0], [-2.0, 4.0], [-3.0, 6.0]]  # lr 0.5, 1.0, 1.5.
    assert int(state.count) == 3
    rate = constant_schedule(0.25)(7)
    assert (float(rate), rate.dtype, rate.weak_type) == (0.25, jnp.float32, False)


def test_a_chain_refuses_a_state_of_another_length():
    params = {"w": jnp.ones(2)}
    optimizer = adamw(1e-3)
    state = optimizer.init(params)
    with pytest.raises(ValueError, match="shorter"):
        optimizer.update({"w": jnp.ones(2)}, state[:2], params)


def test_adamws_mask_keeps_its_leaves_from_decay():
    params = {"decayed": jnp.array([2.0]), "kept": jnp.array([2.0])}
    zero = jax.tree.map(jnp.zeros_like, params)  # Adam's direction is 0 / (0 + eps) = 0.
    optimizer = adamw(0.5, weight_decay=0.1, mask={"decayed": True, "kept": False})
    updates, _ = optimizer.update(zero, optimizer.init(params), params)
    decayed = -float(np.float32(0.1))  # -lr * wd * p = -0.5 * 0.1 * 2, in float32.
    assert {k: float(v[0]) for k, v in updates.items()} == {"decayed": decayed, "kept": 0}


def test_an_update_keeps_each_parameters_dtype():
    params = {"half": jnp.array([1.0], jnp.bfloat16), "full": jnp.array([1.0])}
    updates = {"half": jnp.array([0.5]), "full": jnp.array([0.25])}  # float32 both.
    updated = apply_updates(params, updates)
    assert {k: v.dtype for k, v in updated.items()} == {"half": jnp.bfloat16, "full": jnp.float32}
    assert {k: float(v[0]) for k, v in updated.items()} == {"half": 1.5, "full": 1.25}


def test_first_adam_step_closed_form():
    # With zero moments, step 1 gives m_hat = g and v_hat = g^2, so the direction is
    # g / (|g| + eps), and AdamW adds lr * wd * p.
    params = {"w": jnp.array([1.0, -2.0, 3.0])}
    grads = {"w": jnp.array([0.5, 0.5, -4.0])}
    lr, wd, eps = 0.1, 0.01, 1e-8
    optimizer = adamw(lr, weight_decay=wd, eps=eps)
    updates, _ = optimizer.update(grads, optimizer.init(params), params)
    expected = -lr * (grads["w"] / (jnp.abs(grads["w"]) + eps) + wd * params["w"])
    np.testing.assert_allclose(updates["w"], expected, rtol=1e-6)


def test_update_keeps_state_structure():
    params = small_params()
    optimizer = adamw(1e-3)
    state = optimizer.init(params)
    _, new_state = optimizer.update(quadratic_grads(params, 0), state, params)
    assert jax.tree.structure(state) == jax.tree.structure(new_state)
    assert int(new_state[0].count) == 1
    # A whole-number step count, as a scan carries it from step to step.
    assert state[0].count.dtype == new_state[0].count.dtype == jnp.int32


def test_decay_mask_skips_masked_leaves():
    params = {"decayed": jnp.ones(2), "kept": jnp.ones(2)}
    zero = jax.tree.map(jnp.zeros_like, params)
    transform = add_decayed_weights(0.5, mask={"decayed": True, "kept": False})
    updates, _ = transform.update(zero, transform.init(params), params)
    np.testing.assert_allclose(updates["decayed"], 0.5)
    np.testing.assert_allclose(updates["kept"], 0.0)


def test_a_decay_mask_may_be_a_function_of_the_parameters():
    params = {"decayed": jnp.array([2.0]), "kept": jnp.array([3.0])}
    zero = jax.tree.map(jnp.zeros_like, params)
    transform = add_decayed_weights(0.5, mask=lambda p: {"decayed": True, "kept": p is None})
    updates, _ = transform.update(zero, transform.init(params), params)
    assert {k: float(v[0]) for k, v in updates.items()} == {"decayed": 1.0, "kept": 0.0}


def test_scale_by_adam_alone_is_sign_like_on_first_step():
    transform = scale_by_adam()
    params = {"w": jnp.zeros(3)}
    updates, _ = transform.update({"w": jnp.array([3.0, -0.1, 2.0])}, transform.init(params))
    np.testing.assert_allclose(updates["w"], [1.0, -1.0, 1.0], rtol=1e-6)


def test_adamw_converges_on_a_quadratic():
    target = jnp.array([1.5, -0.5, 2.0])
    params = {"x": jnp.zeros(3)}
    optimizer = adamw(0.05, weight_decay=0.0)
    state = optimizer.init(params)

    @jax.jit
    def step(params, state):
        grads = jax.grad(lambda p: jnp.sum((p["x"] - target) ** 2))(params)
        updates, state = optimizer.update(grads, state, params)
        return apply_updates(params, updates), state

    for _ in range(500):
        params, state = step(params, state)
    np.testing.assert_allclose(params["x"], target, atol=1e-3)


def test_after_every_gradient_keeps_every_value_bit_for_bit():
    # Normal floats only: XLA's CPU arithmetic flushes denormals, in every fusion alike.
    grads = {
        "w": jnp.asarray([[-0.0, 0.0], [1e-30, -3.5]], jnp.float32),
        "b": jnp.asarray([np.inf, -np.inf, 7.0], jnp.float32),
        "c": jnp.asarray([-np.inf], jnp.float32),  # inf and -inf first elements: no NaN.
        "scale": jnp.asarray(-2.0, jnp.float32),
        "empty": jnp.zeros((0, 3), jnp.float32),
    }
    ordered = jax.jit(after_every_gradient)(grads)
    for name, leaf in grads.items():
        # Bits, not values: -0.0 must stay -0.0.
        assert np.asarray(ordered[name]).tobytes() == np.asarray(leaf).tobytes(), name


def test_after_every_gradient_keeps_each_leafs_dtype():
    grads = {"half": jnp.asarray([1.5, -2.0], jnp.bfloat16), "full": jnp.asarray([3.0])}
    ordered = jax.jit(after_every_gradient)(grads)
    assert {k: v.dtype for k, v in ordered.items()} == {"half": jnp.bfloat16, "full": jnp.float32}
    assert np.asarray(ordered["half"], np.float32).tolist() == [1.5, -2.0]


def test_after_every_gradient_spreads_a_nan():
    grads = {"a": jnp.asarray([np.nan, 1.0]), "b": jnp.asarray([2.0, 3.0])}
    ordered = jax.jit(after_every_gradient)(grads)
    assert np.isnan(np.asarray(ordered["b"])).all()
