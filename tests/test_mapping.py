import dataclasses

import jax
import numpy as np
import torch

from jaxclip.config import MappingConfig
from jaxclip.mapping import apply_mapping, init_mapping
from policy_bridge.export import mapping_key_table, to_torch_state_dict
from policy_bridge.torch_mapping import MappingNetwork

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
