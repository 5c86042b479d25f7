import dataclasses

import jax
import numpy as np
import torch

from jaxclip.nn.mapping import MappingConfig, apply_mapping, init_mapping
from policy_bridge.export import mapping_key_table, to_torch_state_dict
from policy_bridge.models.torch_mapping import MappingNetwork

CONFIG = MappingConfig(in_dim=20, out_dim=12, hidden_dim=16, num_layers=4)


def relative_error(ours, theirs) -> float:
    ours, theirs = np.asarray(ours), theirs.detach().numpy()
    return float(np.linalg.norm(ours - theirs) / np.linalg.norm(theirs))


def make_pair(seed=0):
    params, state = init_mapping(jax.random.PRNGKey(seed), CONFIG)
    # Non-trivial BN and biases, so every term of the forward pass is exercised.
    rng = np.random.default_rng(seed)
    params["bn"]["weight"] = rng.uniform(0.5, 1.5, CONFIG.in_dim).astype(np.float32)
    params["bn"]["bias"] = rng.normal(size=CONFIG.in_dim).astype(np.float32)
    for layer in params["layers"]:
        layer["bias"] = rng.normal(0, 10, layer["bias"].shape).astype(np.float32)
    state["bn"]["running_mean"] = rng.normal(size=CONFIG.in_dim).astype(np.float32)
    state["bn"]["running_var"] = rng.uniform(0.5, 2, CONFIG.in_dim).astype(np.float32)
    module = MappingNetwork(CONFIG.in_dim, CONFIG.out_dim, CONFIG.hidden_dim, CONFIG.num_layers)
    module.load_state_dict(to_torch_state_dict(mapping_key_table(params, state)), strict=True)
    return params, state, module


def test_stored_weights_are_scaled_by_the_inverse_lr_multiplier():
    params, _ = init_mapping(jax.random.PRNGKey(0), dataclasses.replace(CONFIG, hidden_dim=256))
    assert 80 < float(np.std(params["layers"][1]["weights"])) < 120


def test_eval_mode_matches_torch():
    params, state, module = make_pair()
    x = np.random.default_rng(1).normal(size=(8, CONFIG.in_dim)).astype(np.float32)
    ours, _ = apply_mapping(params, state, x, CONFIG, train=False)
    theirs = module.eval()(torch.tensor(x))
    assert relative_error(ours, theirs) <= 1e-5


def test_train_mode_matches_torch_including_running_statistics():
    params, state, module = make_pair()
    x = np.random.default_rng(2).normal(3, 2, size=(32, CONFIG.in_dim)).astype(np.float32)
    ours, new_state = apply_mapping(params, state, x, CONFIG, train=True)
    theirs = module.train()(torch.tensor(x))
    assert relative_error(ours, theirs) <= 1e-5
    assert relative_error(new_state["bn"]["running_mean"], module.bn.running_mean) <= 1e-6
    assert relative_error(new_state["bn"]["running_var"], module.bn.running_var) <= 1e-6
    assert int(new_state["bn"]["num_batches_tracked"]) == int(module.bn.num_batches_tracked)


def test_last_layer_is_followed_by_leaky_relu():
    params, state, _ = make_pair()
    x = np.random.default_rng(3).normal(size=(64, CONFIG.in_dim)).astype(np.float32)
    out, _ = apply_mapping(params, state, x, CONFIG, train=False)
    negative = np.asarray(out)[np.asarray(out) < 0]
    # A plain linear output layer would be symmetric; LeakyReLU(0.2) shrinks negatives 5x.
    assert negative.size and np.abs(negative).max() < np.asarray(out).max()


def test_init_shapes_agree_with_apply():
    shapes = jax.eval_shape(lambda: init_mapping(jax.random.PRNGKey(0), CONFIG))
    assert [layer["weights"].shape for layer in shapes[0]["layers"]] == [
        (16, 20),
        (16, 16),
        (16, 16),
        (12, 16),
    ]
    params, state = init_mapping(jax.random.PRNGKey(0), CONFIG)
    out, _ = apply_mapping(params, state, np.zeros((3, 20), np.float32), CONFIG, train=False)
    assert out.shape == (3, CONFIG.out_dim)


def hand_set_mapping():
    """3 layers, 5 -> 8 -> 8 -> 4, with hand-set stored weights (~100x, as the
    lr-multiplier layout stores them), biases, BatchNorm affine and running statistics."""
    config = MappingConfig(in_dim=5, out_dim=4, hidden_dim=8, num_layers=3)
    widths = [5, 8, 8, 4]
    layers = []
    for i in range(3):
        out_dim, in_dim = widths[i + 1], widths[i]
        pattern = (np.arange(out_dim * in_dim).reshape(out_dim, in_dim) * (i + 2)) % 7 - 3
        layers.append(
            {
                "weights": (pattern * 50.0).astype(np.float32),
                "bias": ((np.arange(out_dim) - 2.0) * 10).astype(np.float32),
            }
        )
    index = np.arange(5, dtype=np.float32)
    params = {"bn": {"weight": 1 + 0.1 * index, "bias": 0.05 * index}, "layers": layers}
    state = {
        "bn": {
            "running_mean": 0.1 * index,
            "running_var": 1 + 0.2 * index,
            "num_batches_tracked": np.zeros((), np.int32),
        }
    }
    x = np.array(
        [[0.5, -1.0, 2.0, 0.0, 1.5], [-0.5, 0.25, -2.0, 1.0, 0.75], [1.0, 1.0, -1.0, -1.0, 0.5]],
        np.float32,
    )
    return config, params, state, x


def test_mapping_output_matches_numbers_from_the_reference_formula():
    # Expected values computed once, in float64 NumPy, from REFERENCE §1 alone: BatchNorm, then
    # per layer y = x @ (weights * 0.01 / sqrt(fan_in)).T + bias * 0.01, LeakyReLU(0.2) after
    # every layer including the last, no extra gain. A dropped gain or slope breaks them.
    config, params, state, x = hand_set_mapping()
    eval_out, _ = apply_mapping(params, state, x, config, train=False)
    np.testing.assert_allclose(
        eval_out,
        [
            [-0.00654892, -0.11091550, -0.10922709, -0.01369034],
            [0.14664493, 0.23650856, -0.17187955, 1.09958138],
            [0.38127150, -0.01377691, -0.13082205, 1.13088288],
        ],
        rtol=1e-5,
        atol=1e-7,
    )
    train_out, new_state = apply_mapping(params, state, x, config, train=True)
    np.testing.assert_allclose(
        train_out,
        [
            [-0.03448750, -0.03409295, -0.23843424, 0.46958313],
            [-0.20002513, 1.07533326, 0.01452289, 0.01647706],
            [0.29478042, -0.07969779, 0.18311235, 0.28511147],
        ],
        rtol=1e-5,
        atol=1e-7,
    )
    # Running statistics: momentum 0.1, the unbiased batch variance.
    np.testing.assert_allclose(
        new_state["bn"]["running_mean"],
        [0.03333333, 0.09833333, 0.14666667, 0.27, 0.45166667],
        rtol=1e-5,
    )
    np.testing.assert_allclose(
        new_state["bn"]["running_var"],
        [0.95833333, 1.18208333, 1.69333333, 1.54, 1.64708333],
        rtol=1e-5,
    )
