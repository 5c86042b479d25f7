"""``--precision bf16``: the layers' custom VJP against float32 autodiff, the products XLA runs,
and the option's path through configs, runs and exports."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxclip.nn.layers import (
    apply_equalized_linear,
    apply_linear,
    init_equalized_linear,
    init_linear,
    matmul_nt,
)

BATCH, IN, OUT = 64, 48, 32


def _inputs(seed=0):
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.standard_normal((BATCH, IN)), jnp.float32)
    cotangent = jnp.asarray(rng.standard_normal((BATCH, OUT)), jnp.float32)
    return x, cotangent


LAYERS = {
    "equalized": (
        lambda key: init_equalized_linear(key, IN, OUT, 0.01),
        lambda params, x, precision: apply_equalized_linear(params, x, 0.01, precision),
    ),
    "linear": (
        lambda key: init_linear(key, IN, OUT),
        lambda params, x, precision: apply_linear(params, x, precision),
    ),
}


def _relative(ours, reference):
    ours, reference = np.asarray(ours, np.float64), np.asarray(reference, np.float64)
    return np.linalg.norm(ours - reference) / np.linalg.norm(reference)


@pytest.mark.parametrize("layer", LAYERS)
def test_float32_path_is_bitwise_the_plain_product(layer):
    # The float32 recipe must not change: the literal expression the layers used before the
    # precision option existed is the oracle, bit for bit, forward and backward.
    init, apply = LAYERS[layer]
    params = init(jax.random.PRNGKey(0))
    x, cotangent = _inputs()
    weight_key = "weights" if layer == "equalized" else "weight"

    def before(params, x):
        if layer == "equalized":
            gain = 0.01 / np.sqrt(IN)
            return jnp.dot(x, params["weights"].T) * gain + params["bias"] * 0.01
        return jnp.dot(x, params["weight"].T) + params["bias"]

    def loss(fn):
        return jax.jit(jax.grad(lambda p, x: jnp.sum(fn(p, x) * cotangent), argnums=(0, 1)))

    ours = loss(lambda p, x: apply(p, x, "float32"))(params, x)
    reference = loss(before)(params, x)
    np.testing.assert_array_equal(
        jax.jit(apply, static_argnums=2)(params, x, "float32"), jax.jit(before)(params, x)
    )
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(reference), strict=True):
        np.testing.assert_array_equal(a, b)
    assert ours[0][weight_key].shape == (OUT, IN)


@pytest.mark.parametrize("layer", LAYERS)
def test_bf16_gradients_match_float32_autodiff(layer):
    init, apply = LAYERS[layer]
    params = init(jax.random.PRNGKey(1))
    params = {**params, "bias": params["bias"] + 0.1}  # A non-zero bias, so its grad shows.
    x, cotangent = _inputs(1)

    def grads(precision):
        value_and_grad = jax.value_and_grad(
            lambda p, x: jnp.sum(apply(p, x, precision) * cotangent), argnums=(0, 1)
        )
        return jax.jit(value_and_grad)(params, x)

    (ours_value, ours), (reference_value, reference) = grads("bf16"), grads("float32")
    assert _relative(ours_value, reference_value) <= 1e-2
    ours_leaves, structure = jax.tree.flatten(ours)
    reference_leaves, reference_structure = jax.tree.flatten(reference)
    assert structure == reference_structure
    for ours_leaf, reference_leaf in zip(ours_leaves, reference_leaves, strict=True):
        assert ours_leaf.shape == reference_leaf.shape
        assert ours_leaf.dtype == jnp.float32  # Master weights get float32 gradients.
        assert np.isfinite(ours_leaf).all()
        assert _relative(ours_leaf, reference_leaf) <= 1e-2
    # The bf16 rounding is really there: the two paths are close, not equal.
    assert _relative(ours[1], reference[1]) > 0


def _dots(compiled_text: str) -> list[tuple[list[str], str]]:
    """(operand dtypes, lhs contracting dims) of every dot in XLA's optimised HLO."""
    dtypes = dict(re.findall(r"%([\w.\-]+) = (\w+)\[", compiled_text))
    dots = []
    for line in compiled_text.splitlines():
        match = re.search(r" dot\(%([\w.\-]+), %([\w.\-]+)\).*lhs_contracting_dims=\{(\d+)\}", line)
        if match:
            dots.append(([dtypes[match[1]], dtypes[match[2]]], match[3]))
    return dots


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the CPU backend's AMX forms")
def test_bf16_layer_runs_all_three_products_in_bf16_nn_or_nt_form():
    # What makes bf16 fast on this CPU: XLA runs bf16 x bf16 -> f32 products on AMX only in the
    # NN and NT forms; a product it cannot run that way it silently upcasts to float32. So
    # every product of the forward and of both gradients must read bf16 operands and contract
    # the lhs's last axis (a "TN" weight gradient contracts axis 0).
    weight = jnp.ones((OUT, IN), jnp.float32)
    x, cotangent = _inputs()
    grad = jax.jit(
        jax.value_and_grad(
            lambda w, x: jnp.sum(matmul_nt(x, w, "bf16") * cotangent), argnums=(0, 1)
        )
    )
    dots = _dots(grad.lower(weight, x).compile().as_text())
    assert len(dots) == 3, dots
    for dtypes, lhs_contracting in dots:
        assert dtypes == ["bf16", "bf16"], dots
        assert lhs_contracting == "1", dots


def test_unknown_precision_is_refused():
    with pytest.raises(ValueError, match="precision"):
        matmul_nt(jnp.ones((2, 3)), jnp.ones((4, 3)), "fp8")


def test_bf16_runs_record_their_precision_and_export_float32(cli, synthetic_files, tmp_path):
    import json

    import torch

    from tests.conftest import SMALL_NET, SMALL_PRIOR, assert_clean_failure

    clip, prior = tmp_path / "clip", tmp_path / "prior"
    steps = [
        ("train-clip", "--train", synthetic_files["train"], "--out", clip, "--epochs", "2"),
        ("--batch-size", "64", *SMALL_NET, "--precision", "bf16"),
        ("prior-data", "--clip", clip, "--data", synthetic_files["train"]),
        ("--out", tmp_path / "pairs.npz"),
        ("train-prior", "--train", tmp_path / "pairs.npz", "--out", prior, "--epochs", "2"),
        (*SMALL_PRIOR, "--precision", "bf16"),
        ("export", "--clip", clip, "--prior", prior, "--out", tmp_path / "export"),
        (),
    ]
    for command, more in zip(steps[::2], steps[1::2], strict=True):
        result = cli(*command, *more)
        assert result.code == 0, result.err
    for run in (clip, prior):
        record = json.loads((run / "run.json").read_text())
        assert record["config"]["train"]["precision"] == "bf16"
        assert record["config"]["train"]["matmul_precision"] == "highest"
        assert all(
            np.isfinite(line["train_loss"])
            for line in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())
        )
    for name in ("avclip.pth", "audio_prior.pth"):
        state = torch.load(tmp_path / "export" / name, weights_only=True)["state_dict"]
        floats = {k: v.dtype for k, v in state.items() if v.is_floating_point()}
        assert floats and set(floats.values()) == {torch.float32}, name
    again = cli(*steps[0], *steps[1][:-2], "--precision", "float32", "--resume")
    assert_clean_failure(again, "config differs", "precision")
    assert_clean_failure(cli(*steps[0], "--precision", "fp8"), "--precision", "fp8")


@pytest.mark.parametrize(("name", "hlo"), [("highest", "HIGHEST"), ("high", "HIGH")])
def test_matmul_precision_reaches_every_float32_product_of_the_step(name, hlo):
    import re as regex

    from jaxclip.clip.config import ClipConfig
    from jaxclip.clip.run import ClipRun, small_variant
    from jaxclip.clip.training import init_clip_train_state
    from jaxclip.train.config import TrainConfig
    from jaxclip.train.runners import make_epoch

    config = small_variant(ClipConfig(), hidden_dim=16, num_layers=2)
    train_config = TrainConfig(batch_size=8, matmul_precision=name)
    state = init_clip_train_state(config, train_config)
    data = {"audio": jnp.ones((16, 527)), "video": jnp.ones((16, 512))}
    text = make_epoch(ClipRun(config, train_config)).lower(state, data).as_text()
    precisions = regex.findall(r"dot_general.*?precision = \[(\w+), (\w+)\]", text)
    # Two layers of two towers, forward and two gradients each, and the similarity matrix.
    assert len(precisions) >= 3 * 2 * 2 + 1
    assert set(precisions) == {(hlo, hlo)}


def test_the_device_report_runs_on_cpu(capsys):
    # `bench clip --device gpu` on a CUDA machine; the same code path, on CPU and small.
    import argparse

    from experiments.bench.device import run_device_report
    from jaxclip.clip.config import ClipConfig
    from jaxclip.clip.run import small_variant

    args = argparse.Namespace(
        device="cpu", batch_size=32, steps=2, rounds=1, devices=None, matmul_precision="highest"
    )
    assert run_device_report(args, small_variant(ClipConfig(), hidden_dim=16, num_layers=2)) == 0
    out = capsys.readouterr().out
    assert "jax float32" in out and "jax bf16" in out and " h" in out


def test_the_gpu_report_without_a_gpu_is_a_clean_error(cli):
    import jax

    if jax.devices()[0].platform != "cpu":
        pytest.skip("a GPU is present")
    from tests.conftest import assert_clean_failure

    assert_clean_failure(cli("bench", "clip", "--device", "gpu"), "--device gpu")


def test_one_bf16_step_moves_every_leaf_as_the_float32_step_does():
    """Adam's first step is about -lr * sign(g), so bf16's rounded gradients change it little:
    every parameter that the float32 step moves by ~lr, the bf16 step moves by ~lr too. The
    stored weights are N(0, 1) / 0.01 (|w| ~ 100, a bf16 ulp ~ 0.5 there): weights kept in
    bf16 would lose a 1e-3 update; a dropped input gradient would leave BatchNorm's scale and
    shift with none."""
    from jaxclip.clip.config import ClipConfig
    from jaxclip.clip.run import ClipRun, small_variant
    from jaxclip.clip.training import init_clip_train_state
    from jaxclip.nn.optim import OptimConfig
    from jaxclip.train.config import TrainConfig
    from jaxclip.train.runners import make_epoch

    lr = 1e-3
    config = small_variant(ClipConfig(), hidden_dim=32, num_layers=3)
    rng = np.random.default_rng(0)
    data = {
        "audio": jnp.asarray(rng.normal(-4, 2, (64, 527)).astype(np.float32)),
        "video": jnp.asarray(rng.normal(0, 1, (64, 512)).astype(np.float32)),
    }
    moved = {}
    for precision in ("float32", "bf16"):
        train_config = TrainConfig(
            batch_size=64, optim=OptimConfig(learning_rate=lr), precision=precision
        )
        state = init_clip_train_state(config, train_config)
        before = jax.tree.map(np.asarray, state["params"])
        state, _ = make_epoch(ClipRun(config, train_config))(state, data)  # One step.
        moved[precision] = jax.tree.map(
            lambda new, old: np.asarray(new, np.float64) - old, state["params"], before
        )
    leaves = jax.tree_util.tree_leaves_with_path(moved["float32"])
    for (path, full), half in zip(leaves, jax.tree.leaves(moved["bf16"]), strict=True):
        stepped = np.abs(full) > 0.5 * lr  # Entries the float32 step moved by about lr.
        assert stepped.mean() > 0.5, jax.tree_util.keystr(path)
        close = np.abs(half - full)[stepped] < 0.25 * lr
        assert close.mean() > 0.9, (jax.tree_util.keystr(path), close.mean())
