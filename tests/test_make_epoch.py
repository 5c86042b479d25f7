"""The two epoch constructors (``jaxclip.train.epoch.epoch_body`` and
``jaxclip.train.runners.make_epoch``) on small kinds, in milliseconds: the recipe's minimum
rows, the partial batch, the hyperparameters as the program's inputs (on device and streamed
from the host alike), and what the kind's step is handed."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.cli.arguments import flag_of
from jaxclip.clip.run import ClipRun
from jaxclip.errors import UserInputError
from jaxclip.train.epoch import epoch_body, require_min_rows
from jaxclip.train.runners import make_epoch
from tests.test_run_kind import CLIP, PRIOR, rows


def original(kind):
    return dataclasses.replace(
        kind, train_config=dataclasses.replace(kind.train_config, recipe="original")
    )


def refusal(*args, **kwargs) -> UserInputError:
    with pytest.raises(UserInputError) as refused:
        require_min_rows(*args, **kwargs)
    return refused.value


def test_the_default_recipe_needs_one_full_batch_and_the_original_its_minimum():
    four = {"audio": np.zeros((4, 1))}
    require_min_rows(four, 4, "t.npz")  # Exactly one batch, by default the default recipe.
    refused = refusal(four, 5, "t.npz")
    assert refused.fields == ("batch_size", "recipe")
    assert refused.render(flag_of) == (
        "t.npz: 4 samples is fewer than one batch of 5; lower --batch-size or add data (or "
        "--recipe original, which trains a partial batch)"
    )
    one = {"audio": np.zeros((1, 1))}
    require_min_rows(one, 5, "t.npz", "original")  # By default one row is a partial batch.
    require_min_rows({"audio": np.zeros((2, 1))}, 5, "t.npz", "original", 2)
    assert str(refusal(one, 5, "t.npz", "original", 2)) == (
        "t.npz: 1 samples; training needs at least 2"
    )


def trained(epoch, kind, data, epochs: int = 2):
    state = kind.init_state()
    for _ in range(epochs):
        state, metrics = epoch(state, data)
    return state, metrics


def assert_same(tree, other):
    for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(other), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "kind, data, steps",
    [
        (original(PRIOR), rows(10, 5, 6), 3),  # Two batches of 4, a partial one of 2.
        (original(CLIP), rows(9, 527, 512), 2),  # The 1-row tail: BatchNorm needs 2.
        (PRIOR, rows(10, 5, 6), 2),  # The default recipe drops the partial batch.
    ],
    ids=["prior-partial", "clip-tail", "prior-default"],
)
def test_host_streaming_trains_bitwise_as_the_device_epoch(kind, data, steps):
    on_device, metrics = trained(make_epoch(kind), kind, jax.device_put(data))
    assert metrics["loss"].shape == (steps,)
    for chunk in (1, 2):
        streamed, host_metrics = trained(make_epoch(kind, host_chunk_steps=chunk), kind, data)
        assert_same(streamed, on_device)
        assert_same(host_metrics, metrics)


@pytest.mark.parametrize("host_chunk_steps", [None, 1], ids=["device", "host"])
def test_a_runs_epoch_reads_its_hyperparameters_as_inputs(host_chunk_steps):
    data = rows(8, 5, 6)
    data = data if host_chunk_steps else jax.device_put(data)
    epoch = make_epoch(PRIOR, host_chunk_steps=host_chunk_steps)
    assert {name: value.dtype for name, value in epoch.hyper.items()} == dict.fromkeys(
        PRIOR.hyper_of(), np.dtype("float32")
    )
    assert {name: float(value) for name, value in epoch.hyper.items()} == pytest.approx(
        PRIOR.hyper_of()
    )
    moved, _ = trained(epoch, PRIOR, data, epochs=1)
    # The same compiled program with lr 0 as its input: AdamW moves nothing, decay included.
    epoch.hyper = {**epoch.hyper, "lr": jnp.float32(0.0)}
    frozen, _ = trained(epoch, PRIOR, data, epochs=1)
    assert_same(frozen["params"], PRIOR.init_state()["params"])
    changed = jax.tree.map(lambda a, b: bool(np.any(a != b)), moved["params"], frozen["params"])
    assert all(jax.tree.leaves(changed))  # lr 2e-3: every parameter moved.


@dataclasses.dataclass(frozen=True)
class Watched:
    """A kind that reports what its step is built with, and uses it."""

    inner: object
    seen: list

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def make_step(self, hyper, batch_sharding=None):
        self.seen.append((sorted(hyper), batch_sharding))
        return self.inner.make_step(hyper, batch_sharding)


def test_the_kinds_step_is_built_from_the_traced_values_and_the_batch_sharding():
    sharding = jax.sharding.NamedSharding(
        jax.sharding.Mesh(np.array(jax.devices()[:1]), ("batch",)),
        jax.sharding.PartitionSpec("batch"),
    )
    for epoch_of in (
        lambda kind: make_epoch(kind, batch_sharding=sharding),
        lambda kind: make_epoch(kind, batch_sharding=sharding, host_chunk_steps=1),
        lambda kind: jax.jit(epoch_body(kind, kind.hyper_of(), batch_sharding=sharding)),
    ):
        seen = []
        kind = Watched(original(PRIOR), seen)
        data = rows(10, 5, 6)
        epoch = epoch_of(kind)
        state, _ = epoch(PRIOR.init_state(), jax.device_put(data))
        assert seen and all(entry == (["beta", "lr", "weight_decay"], sharding) for entry in seen)
        assert int(state["epoch"]) == 1


def test_the_clip_epoch_is_the_default_recipes_full_batches():
    kind = ClipRun(CLIP.config, CLIP.train_config)
    _, metrics = make_epoch(kind)(kind.init_state(), jax.device_put(rows(9, 527, 512)))
    assert metrics["loss"].shape == (2,)


def test_a_runs_epoch_donates_its_state_and_carries_the_matmul_precision():
    kind = dataclasses.replace(
        PRIOR, train_config=dataclasses.replace(PRIOR.train_config, matmul_precision="high")
    )
    epoch, state, data = make_epoch(kind), kind.init_state(), jax.device_put(rows(8, 5, 6))
    text = epoch.lower(state, data).as_text()
    precisions = re.findall(r"dot_general.*?precision = \[(\w+), (\w+)\]", text)
    # The encoder's and decoder's three layers, forward and two gradients (the first
    # layer's input gradient aside).
    assert len(precisions) >= 6 * 2 and set(precisions) == {("HIGH", "HIGH")}
    epoch(state, data)
    assert all(leaf.is_deleted() for leaf in jax.tree.leaves(state["params"]))


def test_a_single_run_guards_its_device_epoch_and_lets_a_streamed_one_copy():
    from jaxclip.train.runners import SingleRun

    data = rows(8, 5, 6)
    device = SingleRun(make_epoch(PRIOR), PRIOR.init_state(), jax.device_put(data))
    streamed = SingleRun(make_epoch(PRIOR, host_chunk_steps=1), PRIOR.init_state(), data)
    assert (device.transfers, streamed.transfers) == ("disallow", "allow")
    assert device.compiled_what == "the epoch"
    device.compile()
    with jax.transfer_guard("disallow"):
        metrics, states = device.advance(1, [True])
    assert len(metrics[0]["loss"]) == 2 and int(states[0]["epoch"]) == 1
    assert isinstance(metrics[0]["loss"], np.ndarray)  # Read back to the host, explicitly.


def test_a_data_parallel_epoch_places_its_inputs_by_the_batch_mesh():
    """On a one-device mesh, as over several: the hyperparameters replicated over the mesh,
    and a streamed epoch's chunks split by the batch's sharding."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(jax.devices()[:1]), ("data",))
    by_rows, everywhere = NamedSharding(mesh, PartitionSpec("data")), PartitionSpec()
    data = rows(8, 5, 6)
    for chunks in (None, 1):
        epoch = make_epoch(PRIOR, batch_sharding=by_rows, host_chunk_steps=chunks)
        for leaf in epoch.hyper.values():
            assert isinstance(leaf.sharding, NamedSharding) and leaf.sharding.spec == everywhere
            assert leaf.sharding.mesh == mesh
    assert epoch.batch_sharding is by_rows
    state = jax.device_put(PRIOR.init_state(), NamedSharding(mesh, everywhere))
    run_epoch = epoch.compile_for(state, data)
    state, metrics = run_epoch(state, data)
    assert metrics["loss"].shape == (2,) and int(state["epoch"]) == 1
