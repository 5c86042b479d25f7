import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from jaxclip.nn.layers import apply_linear, apply_linear_to_concat, init_linear
from jaxclip.nn.optim import OptimConfig
from jaxclip.train.checkpoint import read_checkpoint
from jaxclip.train.config import TrainConfig
from jaxclip.train.rundir import checkpoint_path, read_metrics
from policy_bridge.export import prior_key_table, to_torch_state_dict
from policy_bridge.models.torch_prior import CVAE
from prior.config import STEVE1_PRIOR, PriorConfig, PriorObjective
from prior.loss import gaussian_kl
from prior.model import decode, encode, init_cvae, sample_goal
from prior.training import split_cvae_loss, train_prior_run

CONFIG = PriorConfig(input_dim=12, condition_dim=10, hidden_dim=16, latent_dim=6)


def to_torch(params, config=CONFIG) -> CVAE:
    module = CVAE(config.input_dim, config.condition_dim, config.hidden_dim, config.latent_dim)
    module.load_state_dict(to_torch_state_dict(prior_key_table(params)), strict=True)
    return module


def random_inputs(seed=0, n=9):
    rng = np.random.default_rng(seed)
    return (
        rng.normal(size=(n, CONFIG.input_dim)).astype(np.float32),
        rng.normal(size=(n, CONFIG.condition_dim)).astype(np.float32),
    )


def relative_error(ours, theirs):
    theirs = theirs.detach().numpy()
    return np.linalg.norm(np.asarray(ours) - theirs) / np.linalg.norm(theirs)


def test_kl_matches_closed_form_of_diagonal_gaussians():
    rng = np.random.default_rng(0)
    mu, logvar = rng.normal(size=(5, 4)), rng.normal(size=(5, 4)) * 0.5
    var = np.exp(logvar)
    closed = 0.5 * np.sum(var + mu**2 - 1 - np.log(var))
    np.testing.assert_allclose(gaussian_kl(mu, logvar, "sum"), closed, rtol=1e-5)
    np.testing.assert_allclose(gaussian_kl(mu, logvar, "mean"), closed / 5, rtol=1e-5)


def test_kl_matches_monte_carlo_estimate():
    mu, logvar = np.array([[0.7, -0.3]]), np.array([[-0.4, 0.5]])
    std = np.exp(0.5 * logvar)
    z = mu + std * np.random.default_rng(1).normal(size=(400_000, 2))
    log_q = -0.5 * np.sum(((z - mu) / std) ** 2 + logvar + np.log(2 * np.pi), axis=1)
    log_p = -0.5 * np.sum(z**2 + np.log(2 * np.pi), axis=1)
    np.testing.assert_allclose(gaussian_kl(mu, logvar), np.mean(log_q - log_p), rtol=2e-2)


@pytest.mark.parametrize("groups", [1, 4])  # 9 rows: 4 groups are uneven (2, 2, 2, 3).
def test_loss_matches_numpy_reference(groups):
    params = init_cvae(jax.random.PRNGKey(0), CONFIG)
    visual, condition = random_inputs()
    key = jax.random.PRNGKey(3)
    objective = PriorObjective(beta=0.5)
    batch = {"video": visual, "audio": condition}
    loss, metrics = jax.jit(
        lambda p: split_cvae_loss(p, batch, key, CONFIG, objective, groups=groups)
    )(params)
    module = to_torch(params)
    mu, logvar = (
        t.detach().numpy() for t in module.encode(torch.tensor(visual), torch.tensor(condition))
    )
    eps = np.asarray(jax.random.normal(key, mu.shape))
    z = mu + np.exp(0.5 * logvar) * eps
    reconstruction = module.decode(torch.tensor(z), torch.tensor(condition)).detach().numpy()
    mse = np.mean((reconstruction - visual) ** 2)
    kl = -0.5 * np.sum(1 + logvar - mu**2 - np.exp(logvar))
    np.testing.assert_allclose(metrics["mse"], mse, rtol=1e-5)
    np.testing.assert_allclose(metrics["kl"], kl, rtol=1e-5)
    np.testing.assert_allclose(metrics["kl_per_sample"], kl / 9, rtol=1e-5)
    np.testing.assert_allclose(loss, 0.5 * kl + mse, rtol=1e-5)


@pytest.mark.parametrize("groups", [1, 3])
@pytest.mark.parametrize("masked", [False, True])
def test_gradients_match_torch_autograd_in_row_groups(groups, masked):
    params = with_nontrivial_layer_norms(init_cvae(jax.random.PRNGKey(1), CONFIG))
    visual, condition = random_inputs(seed=4)
    key, objective = jax.random.PRNGKey(5), PriorObjective(beta=0.3, kl_reduction="mean")
    mask = np.arange(9) < 7 if masked else None
    grads = jax.jit(
        jax.grad(
            lambda p: split_cvae_loss(
                p,
                {"video": visual, "audio": condition},
                key,
                CONFIG,
                objective,
                mask,
                groups=groups,
            )[0]
        )
    )(params)
    module = to_torch(params)
    real = slice(0, 7) if masked else slice(None)  # The padded rows must not count.
    video, audio = torch.tensor(visual[real]), torch.tensor(condition[real])
    mu, logvar = module.encode(video, audio)
    eps = torch.tensor(np.asarray(jax.random.normal(key, (9, CONFIG.latent_dim)))[real])
    reconstruction = module.decode(mu + torch.exp(0.5 * logvar) * eps, audio)
    kl = torch.mean(-0.5 * torch.sum(1 + logvar - mu**2 - torch.exp(logvar), dim=-1))
    (0.3 * kl + torch.mean((reconstruction - video) ** 2)).backward()
    ours = to_torch_state_dict(prior_key_table(grads))
    for name, parameter in module.named_parameters():
        np.testing.assert_allclose(
            ours[name].numpy(), parameter.grad.numpy(), rtol=1e-4, atol=1e-6, err_msg=name
        )


@pytest.mark.parametrize("precision", ["float32", "bf16"])
def test_layer_of_a_concatenation_is_plain_autodiff_without_the_condition_columns(precision):
    rows, width, condition_width, out = 9, 6, 10, 16
    params = init_linear(jax.random.PRNGKey(0), width + condition_width, out)
    rng = np.random.default_rng(1)
    leading = rng.normal(size=(rows, width)).astype(np.float32)
    condition = rng.normal(size=(rows, condition_width)).astype(np.float32)
    cotangent = rng.normal(size=(rows, out)).astype(np.float32)

    def plain(p, lead, cond):
        x = jnp.concatenate([lead, jax.lax.stop_gradient(cond)], axis=-1)
        return jnp.sum(apply_linear(p, x, precision) * cotangent)

    def ours(p, lead, cond):
        return jnp.sum(apply_linear_to_concat(p, lead, cond, precision) * cotangent)

    grad = jax.jit(jax.grad(ours, argnums=(0, 1, 2)))
    expected = jax.jit(jax.grad(plain, argnums=(0, 1, 2)))(params, leading, condition)
    got = grad(params, leading, condition)
    # The same sums in another order: equal up to float32 rounding (bitwise where the CPU's
    # GEMM kernel splits the contraction alike, as on some hosts and not on others).
    for got_leaf, expected_leaf in zip(
        jax.tree.leaves(got), jax.tree.leaves(expected), strict=True
    ):
        np.testing.assert_allclose(got_leaf, expected_leaf, rtol=1e-5, atol=1e-6)
    assert not np.any(got[2])  # The condition is held constant.
    if precision == "float32":  # torch autograd, with the condition detached, as a second oracle.
        weight = torch.tensor(np.asarray(params["weight"]), requires_grad=True)
        bias = torch.tensor(np.asarray(params["bias"]), requires_grad=True)
        lead = torch.tensor(leading, requires_grad=True)
        x = torch.cat([lead, torch.tensor(condition)], dim=-1)
        (torch.nn.functional.linear(x, weight, bias) * torch.tensor(cotangent)).sum().backward()
        for ours_grad, theirs in (
            (got[0]["weight"], weight),
            (got[0]["bias"], bias),
            (got[1], lead),
        ):
            np.testing.assert_allclose(ours_grad, theirs.grad.numpy(), rtol=1e-5, atol=1e-6)
    # The point of it: no product forms the input gradient of the whole concatenation.
    compiled = grad.lower(params, leading, condition).compile().as_text()
    assert f"[{rows},{width + condition_width}]{{1,0}} dot(" not in compiled
    assert f"[{rows},{width}]{{1,0}} dot(" in compiled


def with_nontrivial_layer_norms(params, seed=0):
    """torch's LayerNorm init (ones, zeros) would hide a swapped or dropped weight or bias."""
    rng = np.random.default_rng(seed)
    for part in ("encoder", "decoder"):
        for norm in ("input_norm", "hidden_norm"):
            size = params[part][norm]["weight"].shape
            params[part][norm] = {
                "weight": rng.uniform(0.5, 1.5, size).astype(np.float32),
                "bias": rng.normal(0, 0.5, size).astype(np.float32),
            }
    return params


def test_encoder_and_decoder_match_torch_layout():
    params = with_nontrivial_layer_norms(init_cvae(jax.random.PRNGKey(1), CONFIG))
    module = to_torch(params)
    visual, condition = random_inputs(2)
    mu, logvar = encode(params, visual, condition, CONFIG)
    torch_mu, torch_logvar = module.encode(torch.tensor(visual), torch.tensor(condition))
    assert relative_error(mu, torch_mu) <= 1e-5 and relative_error(logvar, torch_logvar) <= 1e-5
    z = np.random.default_rng(3).normal(size=(9, CONFIG.latent_dim)).astype(np.float32)
    ours = decode(params, z, condition, CONFIG)
    assert relative_error(ours, module.decode(torch.tensor(z), torch.tensor(condition))) <= 1e-5
    deterministic = sample_goal(params, condition, CONFIG)
    assert relative_error(deterministic, module.sample(torch.tensor(condition), True)) <= 1e-5


def test_init_follows_torch_default_and_steve1_sizes_are_a_config_away():
    params = init_cvae(jax.random.PRNGKey(0), PriorConfig())
    bound = 1 / np.sqrt(1024)
    weight = np.asarray(params["encoder"]["input"]["weight"])
    assert weight.shape == (256, 1024) and np.abs(weight).max() <= bound
    assert np.abs(weight).max() > 0.9 * bound
    steve1 = jax.eval_shape(lambda: init_cvae(jax.random.PRNGKey(0), STEVE1_PRIOR))
    assert steve1["encoder"]["output"]["weight"].shape == (1024, 512)
    assert steve1["decoder"]["input"]["weight"].shape == (512, 1024)


def test_stochastic_sampling_averages_draws():
    params = init_cvae(jax.random.PRNGKey(0), CONFIG)
    _, condition = random_inputs()
    one = sample_goal(params, condition, CONFIG, key=jax.random.PRNGKey(0))
    many = sample_goal(params, condition, CONFIG, key=jax.random.PRNGKey(0), samples=64)
    zero = sample_goal(params, condition, CONFIG)
    assert one.shape == many.shape == (9, CONFIG.input_dim)
    assert jnp.linalg.norm(many - zero) < jnp.linalg.norm(one - zero)


def small_prior_data(seed, n=96):
    rng = np.random.default_rng(seed)
    condition = rng.normal(size=(n, CONFIG.condition_dim)).astype(np.float32)
    mixing = np.random.default_rng(0).normal(size=(CONFIG.condition_dim, CONFIG.input_dim))
    visual = np.tanh(condition @ mixing).astype(np.float32)
    return {"audio": condition, "video": visual}


TRAIN = TrainConfig(batch_size=32, optim=OptimConfig(learning_rate=3e-3))


def test_best_checkpoint_is_the_epoch_of_lowest_validation_loss(tmp_path):
    train, val = small_prior_data(1), small_prior_data(2)
    # At this learning rate the validation loss goes up and down, so "best" != "last".
    noisy = dataclasses.replace(TRAIN, optim=OptimConfig(learning_rate=0.2))
    train_prior_run(
        tmp_path,
        CONFIG,
        PriorObjective(),
        noisy,
        train,
        val,
        epochs=12,
        checkpoint_every=4,
        resume=False,
    )
    records = read_metrics(tmp_path)
    best_epoch = min(records, key=lambda r: r["val_loss"])["epoch"]
    assert best_epoch != 12
    for record in records:  # The objective's terms, and the KL per sample, beside the loss.
        assert record["val_loss"] == pytest.approx(record["val_kl"] + record["val_mse"])
        assert record["val_kl_per_sample"] < record["val_kl"]
    _, meta = read_checkpoint(checkpoint_path(tmp_path, "best"))
    assert meta["epoch"] == best_epoch
    _, last_meta = read_checkpoint(checkpoint_path(tmp_path, "last"))
    assert last_meta["best"]["epoch"] == best_epoch


def test_best_is_written_with_last_and_is_the_best_epochs_state(tmp_path):
    train, val = small_prior_data(1), small_prior_data(2)
    # At this learning rate the validation loss goes up and down (best at epochs 1, 7, 11).
    noisy = dataclasses.replace(TRAIN, optim=OptimConfig(learning_rate=0.2))
    best_file = checkpoint_path(tmp_path / "long", "best")
    seen = {}  # epoch -> the epoch best.npz holds after it (None: no file yet)

    def look(epoch):
        seen[epoch] = read_checkpoint(best_file)[1]["epoch"] if best_file.is_file() else None

    def train_run(run_dir, epochs, checkpoint_every, on_epoch_end=None):
        train_prior_run(
            run_dir,
            CONFIG,
            PriorObjective(),
            noisy,
            train,
            val,
            epochs=epochs,
            checkpoint_every=checkpoint_every,
            resume=False,
            on_epoch_end=on_epoch_end,
        )

    train_run(tmp_path / "long", 12, 4, look)
    losses = {r["epoch"]: r["val_loss"] for r in read_metrics(tmp_path / "long")}
    best_by = {end: min(range(1, end + 1), key=losses.get) for end in (4, 8, 12)}
    # The case that matters: a best epoch that is no checkpoint epoch is held until one.
    assert any(epoch % 4 for epoch in best_by.values()), best_by
    # Between checkpoints the file is untouched; at each checkpoint it is the best so far.
    expected = {e: (best_by[4 * (e // 4)] if e >= 4 else None) for e in range(1, 13)}
    assert seen == expected
    # Its content: the state of that epoch, as a run stopped there has it in ``last``.
    train_run(tmp_path / "stopped", best_by[12], 100)
    best_arrays = read_checkpoint(best_file)[0]
    stopped_arrays = read_checkpoint(checkpoint_path(tmp_path / "stopped", "last"))[0]
    assert best_arrays.keys() == stopped_arrays.keys()
    for key in best_arrays:
        np.testing.assert_array_equal(best_arrays[key], stopped_arrays[key], err_msg=key)


def test_prior_resume_is_bitwise_identical(tmp_path):
    train, val = small_prior_data(1), small_prior_data(2)
    kwargs = dict(epochs=5, checkpoint_every=2)
    train_prior_run(
        tmp_path / "whole", CONFIG, PriorObjective(), TRAIN, train, val, resume=False, **kwargs
    )

    def interrupt(epoch):
        if epoch == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_prior_run(
            tmp_path / "cut",
            CONFIG,
            PriorObjective(),
            TRAIN,
            train,
            val,
            resume=False,
            on_epoch_end=interrupt,
            **kwargs,
        )
    train_prior_run(
        tmp_path / "cut", CONFIG, PriorObjective(), TRAIN, train, val, resume=True, **kwargs
    )
    for which in ("last", "best"):
        whole = read_checkpoint(checkpoint_path(tmp_path / "whole", which))[0]
        cut = read_checkpoint(checkpoint_path(tmp_path / "cut", which))[0]
        for key in whole:
            np.testing.assert_array_equal(whole[key], cut[key], err_msg=f"{which} {key}")
