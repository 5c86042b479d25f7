"""The training recipes against independent oracles: torch's own AdamW and BatchNorm1d driven
the way the released train_avclip.py drives them, closed-form answers, and hand arithmetic."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from experiments.cli.clip import clip_run_from_args
from experiments.cli.parser import build_parser
from jaxclip.clip.loss import symmetric_infonce_loss
from jaxclip.clip.run import ClipRun
from jaxclip.clip.training import (
    init_clip_train_state,
    original_test_metrics,
)
from jaxclip.nn.layers import apply_batch_norm, init_batch_norm
from jaxclip.train.chunked import mean_over_batches
from jaxclip.train.config import TrainConfig
from jaxclip.train.epoch import epoch_order
from jaxclip.train.runners import make_epoch
from policy_bridge.export import clip_key_table, to_torch_state_dict
from policy_bridge.models.torch_mapping import AudioVideoProjections
from prior.config import PriorConfig, PriorObjective
from prior.loss import cvae_loss
from prior.model import decode, encode, init_cvae
from prior.training import validation_loss
from tests.step_kind import StepKind

HIDDEN, LAYERS, BATCH = 16, 3, 16


def cli_configs(*extra):
    """The configs exactly as ``steve-audio train-clip`` builds them from its flags."""
    args = build_parser().parse_args(
        ["train-clip", "--train", "t.npz", "--out", "o", "--batch-size", str(BATCH)]
        + ["--hidden-dim", str(HIDDEN), "--num-layers", str(LAYERS), *extra]
    )
    kind = clip_run_from_args(args)
    return kind.config, kind.train_config


def random_pairs(n, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "audio": rng.normal(-4, 2, (n, 527)).astype(np.float32),
        "video": rng.normal(0, 1, (n, 512)).astype(np.float32),
    }


def torch_model_like(state) -> AudioVideoProjections:
    model = AudioVideoProjections(hidden=HIDDEN, num_layers=LAYERS).train()
    table = clip_key_table(state["params"], state["model_state"])
    model.load_state_dict(to_torch_state_dict(table), strict=True)
    return model


def torch_original_epoch(model, optimizer, data, order, batch_size, steps_per_batch):
    """train_avclip.py's epoch: batches [i*B, (i+1)*B) of the permuted arrays, the last one
    partial, ``optimizer.step()`` in train_batch and again in the loop."""
    audio = torch.from_numpy(data["audio"][order])
    video = torch.from_numpy(data["video"][order])
    for start in range(0, len(order), batch_size):
        optimizer.zero_grad()
        loss = model(audio[start : start + batch_size], video[start : start + batch_size])
        loss.backward()
        for _ in range(steps_per_batch):
            optimizer.step()


def assert_same_params(state, model, *, rtol, atol, outliers=0.0):
    """Every parameter as torch's, within (rtol, atol); ``outliers`` is the share of each
    parameter's elements that may miss it by up to 10 atol (see the caller)."""
    ours = clip_key_table(state["params"], state["model_state"])
    theirs = model.state_dict()
    assert set(ours) == set(theirs)
    for key, value in ours.items():
        expected = theirs[key].detach().numpy()
        if key.endswith("num_batches_tracked"):
            assert int(value) == int(expected), key
            continue
        missed = ~np.isclose(value, expected, rtol=rtol, atol=atol)
        assert missed.mean() <= outliers, (key, int(missed.sum()), missed.size)
        np.testing.assert_allclose(value, expected, rtol=rtol, atol=10 * atol, err_msg=key)


@pytest.mark.parametrize(
    "recipe, rows, steps_per_batch",
    [
        ("default", BATCH, 1),
        ("original", BATCH, 2),
        ("original", BATCH + 6, 2),
        ("original", BATCH + 2, 2),  # The smallest partial batch that trains: 2 rows.
    ],
)
def test_cli_step_matches_torch_adamw_on_every_parameter(recipe, rows, steps_per_batch):
    # A large decay, so decoupled weight decay on any parameter (BatchNorm and the logit scale
    # included) is far above float noise, and would show if a parameter were skipped.
    config, train_config = cli_configs("--lr", "0.01", "--weight-decay", "0.5", "--recipe", recipe)
    data = random_pairs(rows)
    state = init_clip_train_state(config, train_config)
    model = torch_model_like(state)
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.01, weight_decay=0.5)
    order = np.asarray(epoch_order(state, rows)[0])

    state, metrics = make_epoch(ClipRun(config, train_config))(state, jax.device_put(data))
    torch_original_epoch(model, optimizer, data, order, BATCH, steps_per_batch)

    assert metrics["loss"].shape == (-(-rows // BATCH),)  # The partial batch trained last.
    # Adam's first steps divide by |g| + eps: where a gradient is near eps (1e-8), float32
    # noise in it (which differs with the CPU's kernels: AVX2 or AVX-512) reaches the update
    # almost undamped, up to a few 1e-3 of the step (lr = 0.01), on an element here and there.
    # The decay this test is about moves every weight of a parameter by lr * wd * |p| =
    # 0.005 |p|: a parameter it skipped would miss on far more than 1 % of its elements.
    assert_same_params(state, model, rtol=1e-5, atol=1e-5, outliers=0.01)


def test_default_recipe_drops_the_partial_batch():
    config, train_config = cli_configs()
    state = init_clip_train_state(config, train_config)
    _, metrics = make_epoch(ClipRun(config, train_config))(state, jax.device_put(random_pairs(22)))
    assert metrics["loss"].shape == (1,)


def test_logit_scale_is_unclamped_by_default():
    config, train_config = cli_configs("--lr", "0.01")
    start = math.log(200.0)  # Above open_clip's clamp at ln(100).
    state = init_clip_train_state(config, train_config)
    state["params"]["logit_scale"] = jnp.asarray(start, jnp.float32)
    state, _ = make_epoch(ClipRun(config, train_config))(state, jax.device_put(random_pairs(BATCH)))
    assert float(state["params"]["logit_scale"]) > math.log(100.0)

    clamped_config, _ = cli_configs("--lr", "0.01", "--clamp-logit-scale")
    state = init_clip_train_state(clamped_config, train_config)
    state["params"]["logit_scale"] = jnp.asarray(start, jnp.float32)
    state, _ = make_epoch(ClipRun(clamped_config, train_config))(
        state, jax.device_put(random_pairs(BATCH))
    )
    assert float(state["params"]["logit_scale"]) <= math.log(100.0) + 1e-6


def test_masked_infonce_equals_the_unmasked_loss_on_the_real_rows():
    data = random_pairs(10, seed=3)
    audio, video = data["video"][:, :8], data["video"][:, 8:16]
    mask = np.arange(10) < 7
    masked = symmetric_infonce_loss(audio, video, 2.0, jnp.asarray(mask))[1]
    # torch's cross-entropy on the 7 real rows alone.
    a = F.normalize(torch.from_numpy(audio[:7]), dim=-1)
    v = F.normalize(torch.from_numpy(video[:7]), dim=-1)
    logits = math.exp(2.0) * v @ a.T
    labels = torch.arange(7)
    assert float(masked["loss_v2a"]) == pytest.approx(float(F.cross_entropy(logits, labels)), 1e-5)
    assert float(masked["loss_a2v"]) == pytest.approx(
        float(F.cross_entropy(logits.T, labels)), 1e-5
    )
    accuracy = float((logits.argmax(dim=1) == labels).float().mean())
    assert float(masked["acc_v2a"]) == pytest.approx(accuracy)
    grads = jax.grad(lambda a: symmetric_infonce_loss(a, video, 2.0, jnp.asarray(mask))[0])(audio)
    assert np.isfinite(grads).all() and np.all(np.asarray(grads)[7:] == 0)


def test_masked_batch_norm_uses_only_the_real_rows():
    x = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    x[5:] = 1e3  # Padding far from the data: it would dominate the statistics if counted.
    params, state = init_batch_norm(3)
    y, new_state = apply_batch_norm(
        params, state, x, train=True, momentum=0.1, eps=1e-5, mask=jnp.arange(8) < 5
    )
    bn = torch.nn.BatchNorm1d(3).train()
    expected = bn(torch.from_numpy(x[:5])).detach().numpy()
    np.testing.assert_allclose(np.asarray(y)[:5], expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(new_state["running_mean"], bn.running_mean.numpy(), rtol=1e-5)
    np.testing.assert_allclose(new_state["running_var"], bn.running_var.numpy(), rtol=1e-5)


def test_masked_prior_loss_equals_the_loss_on_the_real_rows():
    config = PriorConfig(input_dim=6, condition_dim=5, hidden_dim=8, latent_dim=3)
    params = init_cvae(jax.random.PRNGKey(0), config)
    rng = np.random.default_rng(1)
    audio = rng.normal(size=(8, 5)).astype(np.float32)
    video = rng.normal(size=(8, 6)).astype(np.float32)
    key = jax.random.PRNGKey(2)
    # The real rows alone, by hand: the padded batch draws eps for all 8 rows.
    mu, logvar = (np.asarray(t) for t in encode(params, video[:5], audio[:5], config))
    eps = np.asarray(jax.random.normal(key, (8, config.latent_dim)))[:5]
    reconstruction = decode(params, mu + np.exp(0.5 * logvar) * eps, audio[:5], config)
    mse = np.mean((np.asarray(reconstruction) - video[:5]) ** 2)
    kl = -0.5 * np.sum(1 + logvar - mu**2 - np.exp(logvar))
    for reduction, expected_kl in (("sum", kl), ("mean", kl / 5)):
        objective = PriorObjective(beta=0.5, kl_reduction=reduction)
        batch = {"audio": audio, "video": video}
        loss, metrics = cvae_loss(params, batch, key, config, objective, jnp.arange(8) < 5)
        np.testing.assert_allclose(metrics["mse"], mse, rtol=1e-5)
        np.testing.assert_allclose(metrics["kl"], expected_kl, rtol=1e-5)
        np.testing.assert_allclose(loss, 0.5 * expected_kl + mse, rtol=1e-5)


def test_every_epoch_draws_a_different_permutation():
    rows, batch_size = 12, 4

    def recording_step(state, batch, key):
        return state, {"rows": batch["row"]}

    run_epoch = make_epoch(StepKind(recording_step, TrainConfig(batch_size=batch_size)))
    state = {"key": jax.random.PRNGKey(0), "epoch": jnp.zeros((), jnp.int32)}
    data = jax.device_put({"row": jnp.arange(rows)})
    orders = []
    for _ in range(3):
        state, metrics = run_epoch(state, data)
        orders.append(np.asarray(metrics["rows"]).reshape(-1))
    for order in orders:
        assert sorted(order.tolist()) == list(range(rows))  # Each epoch covers every row once.
    assert not np.array_equal(orders[0], orders[1])
    assert not np.array_equal(orders[1], orders[2])
    assert not np.array_equal(orders[0], np.arange(rows))


def test_original_test_draws_with_replacement():
    # One pair: every draw is 1200 copies of it, so all logits tie. Closed form: the loss is
    # log(1200), and only the first copy is its own argmax: top-1 = 1/1200.
    one = np.ones((1, 4), np.float32)
    metrics = original_test_metrics(one, one, jnp.asarray(0.0), seed=7)
    assert metrics["loss_1200"] == pytest.approx(math.log(1200), rel=1e-5)
    assert metrics["top1_1200_a2v"] == pytest.approx(1 / 1200)
    # Two orthogonal pairs: 1200 draws from 2 rows; only each row's first copy hits.
    two = np.eye(2, dtype=np.float32)
    assert original_test_metrics(two, two, jnp.asarray(0.0), seed=7)["top1_1200_v2a"] == (
        pytest.approx(2 / 1200)
    )
    # 1200 orthogonal pairs: with replacement about 1 - 1/e of the draws are first copies;
    # without replacement the answer would be 1.0.
    many = np.eye(1200, dtype=np.float32)
    top1 = original_test_metrics(many, many, jnp.asarray(0.0), seed=7)["top1_1200_a2v"]
    assert 0.60 < top1 < 0.66


def test_batch_means_count_every_row():
    rows = {"x": np.arange(5.0)}
    # Batches [0, 1], [2, 3], [4]: the partial one is a batch of its own.
    assert mean_over_batches(lambda batch, _: batch["x"].shape[0], rows, 2) == pytest.approx(5 / 3)
    assert mean_over_batches(lambda batch, _: batch["x"].sum(), rows, 2) == pytest.approx(
        (1 + 5 + 4) / 3
    )


def test_prior_validation_z_is_fixed_by_default_and_fresh_per_epoch_in_the_original():
    config = PriorConfig(input_dim=512, condition_dim=512, hidden_dim=8, latent_dim=4)
    params = init_cvae(jax.random.PRNGKey(0), config)
    rng = np.random.default_rng(0)
    data = {k: rng.normal(size=(10, 512)).astype(np.float32) for k in ("audio", "video")}
    objective = PriorObjective()
    fixed = [validation_loss(params, data, config, objective, 4) for _ in range(2)]
    fresh = [validation_loss(params, data, config, objective, 4, epoch=e) for e in (1, 2)]
    assert fixed[0] == fixed[1]
    assert fresh[0] != fresh[1]


# --- A dataset smaller than one batch --------------------------------------------------------

SMALL_SET, ORIGINAL_BATCH = 300, 1024


def test_original_recipe_trains_fewer_rows_than_a_batch_as_torch_does(cli, tmp_path):
    """train_avclip.py's DataLoader (drop_last=False) makes 300 rows one batch of 300: one
    epoch is one batch and its two optimizer.step() calls."""
    from jaxclip.clip.run import load_clip_run
    from jaxclip.fileio import save_npz_atomic

    data = random_pairs(SMALL_SET)
    save_npz_atomic(tmp_path / "small.npz", data)
    flags = [
        "train-clip", "--train", tmp_path / "small.npz", "--batch-size", ORIGINAL_BATCH,
        "--hidden-dim", HIDDEN, "--num-layers", LAYERS, "--lr", "0.01", "--weight-decay", "0.5",
        "--epochs", "1",
    ]  # fmt: skip
    refused = cli(*flags, "--out", tmp_path / "default")
    assert refused.code == 2 and "300 samples is fewer than one batch of 1024" in refused.err
    result = cli(*flags, "--out", tmp_path / "original", "--recipe", "original")
    assert result.code == 0, result.err

    config, train_config, state, _ = load_clip_run(tmp_path / "original")
    initial = init_clip_train_state(config, train_config)
    model = torch_model_like(initial)
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.01, weight_decay=0.5)
    order = np.asarray(epoch_order(initial, SMALL_SET)[0])
    torch_original_epoch(model, optimizer, data, order, ORIGINAL_BATCH, steps_per_batch=2)
    leaves = jax.tree.leaves(state["opt_state"])
    counts = [leaf for leaf in leaves if leaf.ndim == 0 and leaf.dtype.kind == "i"]
    assert counts and all(int(count) == 2 for count in counts)  # Two AdamW steps.
    # As above, a gradient near Adam's eps passes its float32 noise to the update; summed
    # over 300 rows, that noise reaches a few 1e-3 of the step (lr = 0.01), past atol on an
    # element here and there (with AVX-512 kernels: 1 of a bias's 512).
    assert_same_params(state, model, rtol=1e-5, atol=5e-5, outliers=0.01)


def test_original_recipe_trains_a_prior_on_fewer_rows_than_a_batch_as_torch_does(cli, tmp_path):
    """train_audio_prior.py: one batch of all 300 rows per epoch, one AdamW step each; two
    epochs, each with its own permutation and z."""
    from jaxclip.fileio import save_npz_atomic
    from policy_bridge.export import prior_key_table
    from policy_bridge.models.torch_prior import CVAE
    from prior.training import init_prior_train_state, load_prior_run

    rng = np.random.default_rng(3)
    data = {k: rng.normal(0, 1, (SMALL_SET, 512)).astype(np.float32) for k in ("audio", "video")}
    save_npz_atomic(tmp_path / "small.npz", data)
    flags = [
        "train-prior", "--train", tmp_path / "small.npz", "--hidden-dim", "32", "--latent-dim",
        "8", "--lr", "0.01", "--weight-decay", "0.5", "--epochs", "2",
    ]  # fmt: skip
    refused = cli(*flags, "--out", tmp_path / "default")
    assert refused.code == 2 and "300 samples is fewer than one batch of 2048" in refused.err
    result = cli(*flags, "--out", tmp_path / "original", "--recipe", "original")
    assert result.code == 0, result.err

    config, _, params, record = load_prior_run(tmp_path / "original", "last")
    from jaxclip.train.config import train_config_from_dict

    initial = init_prior_train_state(config, train_config_from_dict(record["config"]["train"]))
    module = CVAE(512, 512, 32, 8)
    module.load_state_dict(to_torch_state_dict(prior_key_table(initial["params"])), strict=True)
    optimizer = torch.optim.AdamW(module.parameters(), lr=0.01, weight_decay=0.5)
    for epoch in range(2):
        order, step_key = epoch_order({**initial, "epoch": jnp.int32(epoch)}, SMALL_SET)
        order = np.asarray(order)
        # The masked step's z: the first 300 rows of its draw for the padded batch of 2048.
        noise = jax.random.normal(jax.random.fold_in(step_key, 0), (2048, 8), jnp.float32)
        video, audio = (torch.from_numpy(data[k][order]) for k in ("video", "audio"))
        optimizer.zero_grad()
        mu, logvar = module.encode(video, audio)
        z = mu + torch.exp(0.5 * logvar) * torch.from_numpy(np.array(noise[:SMALL_SET]))
        kl = -0.5 * torch.sum(1 + logvar - mu**2 - torch.exp(logvar))
        (kl + torch.mean((module.decode(z, audio) - video) ** 2)).backward()
        optimizer.step()
    ours = to_torch_state_dict(prior_key_table(params))
    assert ours.keys() == module.state_dict().keys()
    for key, value in module.state_dict().items():  # Adam's near-eps noise, as above.
        np.testing.assert_allclose(ours[key].numpy(), value.numpy(), rtol=1e-5, atol=5e-5)
