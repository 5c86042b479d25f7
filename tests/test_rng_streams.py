"""The random streams keep their contract: two steps, two batches or two epochs draw
different noise or rows, and the same seed draws the same again. Each test makes the draw the
only thing that can differ (identical rows, a learning rate too small to move a float32
weight), so a reused key shows as two equal numbers. The partial batch's own key is checked
where two paths compute it apart (tests/test_streaming.py: host-streamed against
device-resident, both with a partial batch)."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxclip.clip.training as clip_training
from jaxclip.clip.config import ClipConfig
from jaxclip.clip.run import ClipRun, small_variant
from jaxclip.clip.training import init_clip_train_state, original_test_metrics
from jaxclip.nn.optim import OptimConfig
from jaxclip.train.config import TrainConfig
from jaxclip.train.run import fit_spec, run_record
from jaxclip.train.runners import make_epoch
from prior.config import PriorConfig, PriorObjective
from prior.model import init_cvae
from prior.training import PriorRun, init_prior_train_state, validation_loss

PRIOR = PriorConfig(hidden_dim=16, latent_dim=4)
FROZEN = OptimConfig(learning_rate=1e-30, weight_decay=0.0)  # Updates below float32's ulp.


def identical_rows(count: int, seed: int = 0) -> dict:
    """``count`` copies of one (audio, video) pair: every batch holds the same rows."""
    rng = np.random.default_rng(seed)
    one = {key: rng.normal(size=(1, 512)).astype(np.float32) for key in ("audio", "video")}
    return {key: jnp.asarray(np.repeat(row, count, axis=0)) for key, row in one.items()}


def prior_step_losses(rows: int, epochs: int = 2) -> np.ndarray:
    train_config = TrainConfig(batch_size=8, seed=0, optim=FROZEN)
    run_epoch = make_epoch(PriorRun(PRIOR, PriorObjective(kl_reduction="mean"), train_config))
    state = init_prior_train_state(PRIOR, train_config)
    params = jax.tree.map(np.asarray, state["params"])
    data = identical_rows(rows)
    losses = []
    for _ in range(epochs):
        state, metrics = run_epoch(state, data)
        losses.extend(np.asarray(metrics["loss"]).tolist())
    moved = zip(jax.tree.leaves(params), jax.tree.leaves(state["params"]), strict=True)
    for before, after in moved:  # The weights did not move (a zero bias reaches 1e-29).
        np.testing.assert_allclose(after, before, rtol=1e-7, atol=1e-25)
    return np.asarray(losses)


def test_every_prior_step_of_every_epoch_draws_its_own_z():
    # 32 identical rows at 8: four steps an epoch on the same rows and the same weights, so
    # only z can make two steps' losses differ.
    losses = prior_step_losses(32)
    assert losses.shape == (8,)
    assert len(set(losses.tolist())) == 8, losses
    np.testing.assert_array_equal(prior_step_losses(32), losses)  # Same seed.


def test_original_prior_validation_draws_a_z_per_batch_and_per_epoch():
    params = init_cvae(jax.random.PRNGKey(0), PRIOR)
    objective = PriorObjective()
    three_batches, one_batch = identical_rows(24), identical_rows(8)
    loss = validation_loss(params, three_batches, PRIOR, objective, 8, epoch=1)
    # Under a shared z the three identical batches would give the first batch's loss.
    assert loss != validation_loss(params, one_batch, PRIOR, objective, 8, epoch=1)
    assert loss == validation_loss(params, three_batches, PRIOR, objective, 8, epoch=1)
    assert loss != validation_loss(params, three_batches, PRIOR, objective, 8, epoch=2)


def record_draws(monkeypatch) -> list:
    """Patches the 1200-row test's batch loss to record the audio rows of each draw."""
    real, draws = clip_training._batch_loss, []

    def recording(audio, video, logit_scale):
        draws.append(np.asarray(audio).copy())
        return real(audio, video, logit_scale)

    monkeypatch.setattr(clip_training, "_batch_loss", recording)
    return draws


def test_the_original_test_draws_ten_different_sets_of_1200_rows(monkeypatch):
    rows = np.zeros((5000, 4), np.float32)
    rows[:, 0] = np.arange(5000)  # Each row carries its own index.
    draws = record_draws(monkeypatch)
    original_test_metrics(rows, rows, jnp.asarray(0.0), seed=(3, 1))
    first = [draw[:, 0].astype(int) for draw in draws]
    assert len(first) == 10 and all(d.shape == (1200,) for d in first)
    assert len({tuple(d) for d in first}) == 10  # Ten different draws, not one ten times.
    draws.clear()
    original_test_metrics(rows, rows, jnp.asarray(0.0), seed=(3, 1))
    assert all(np.array_equal(a, b[:, 0]) for a, b in zip(first, draws, strict=True))


def test_each_epoch_validates_on_its_own_1200_row_draws(monkeypatch, tmp_path):
    config = small_variant(ClipConfig(), hidden_dim=16, num_layers=2)
    train_config = TrainConfig(batch_size=16, seed=5)
    rng = np.random.default_rng(0)
    val = {
        "audio": rng.normal(size=(300, 527)).astype(np.float32),
        "video": rng.normal(size=(300, 512)).astype(np.float32),
    }
    kind = ClipRun(config, train_config)
    spec = fit_spec(
        kind, tmp_path / "run", run_record(kind, val), val, val, epochs=3, checkpoint_every=1
    )
    state = init_clip_train_state(config, train_config)
    draws = record_draws(monkeypatch)

    def draws_at(epoch: int) -> list:
        draws.clear()
        spec.evaluate({**state, "epoch": jnp.int32(epoch)})  # The same weights each time.
        return [draw for draw in draws if len(draw) == 1200]  # Not the full-set batches.

    first, again, second = draws_at(1), draws_at(1), draws_at(2)
    assert len(first) == 10
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not any(np.array_equal(a, b) for a, b in zip(first, second, strict=True))
