"""Sizes that cannot train are refused before anything is allocated or compiled: the memory
estimate against the real initialised state, and the refusals through the CLI."""

import time

import jax
import numpy as np
import pytest

from experiments.sweep.kinds import clip_configs, prior_configs
from experiments.sweep.spec import BASE_ONLY, CLIP_SETTINGS, PRIOR_SETTINGS
from jaxclip.clip.run import clip_step_estimate
from jaxclip.clip.training import init_clip_train_state
from jaxclip.memory import ADAM_COPIES
from prior.training import init_prior_train_state, prior_step_estimate
from tests.conftest import assert_clean_failure
from tests.test_devices import run_in_process

DEFAULTS = {
    kind: {name: default for name, (_, default) in {**settings, **BASE_ONLY[kind]}.items()}
    for kind, settings in (("clip", CLIP_SETTINGS), ("prior", PRIOR_SETTINGS))
}


def parameter_count(state) -> int:
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(state["params"]))


@pytest.mark.parametrize("hidden, layers", [(32, 3), (48, 5), (1024, 10)])
def test_the_clip_estimate_counts_the_parameters_that_init_makes(hidden, layers):
    config, train_config = clip_configs(
        {**DEFAULTS["clip"], "hidden_dim": hidden, "num_layers": layers}
    )
    real = jax.eval_shape(lambda: init_clip_train_state(config, train_config))
    estimate = clip_step_estimate(config, 256)
    assert estimate["gradients"] == 4 * parameter_count(real)
    assert estimate["state"] == ADAM_COPIES * estimate["gradients"]
    # Per net, the layers' inputs and outputs: in + out + 2 * hidden * (layers - 1).
    widths = (527 + 512) + (512 + 512) + 2 * 2 * hidden * (layers - 1)
    assert estimate["activations"] == 2 * 4 * 256 * widths + 4 * 4 * 256 * 256


@pytest.mark.parametrize("hidden, latent", [(32, 8), (256, 256), (512, 512)])
def test_the_prior_estimate_counts_the_parameters_that_init_makes(hidden, latent):
    config, _, train_config = prior_configs(
        {**DEFAULTS["prior"], "hidden_dim": hidden, "latent_dim": latent}
    )
    real = jax.eval_shape(lambda: init_prior_train_state(config, train_config))
    assert prior_step_estimate(config, 64)["gradients"] == 4 * parameter_count(real)


@pytest.mark.parametrize(
    "flags",
    [
        ["--hidden-dim", "10000000"],
        ["--num-layers", "256", "--hidden-dim", "100000"],
        ["--batch-size", "100000000"],
    ],
)
def test_a_clip_run_too_large_for_memory_is_refused_at_once(cli, synthetic_files, tmp_path, flags):
    started = time.perf_counter()
    result = cli(
        "train-clip", "--train", synthetic_files["train"], "--out", tmp_path / "run",
        "--recipe", "original", *flags,
    )  # fmt: skip
    assert_clean_failure(result, "training needs about", "GiB", "more than the host's available")
    assert time.perf_counter() - started < 20  # Nothing allocated, nothing traced layer by layer.
    assert not (tmp_path / "run").exists()


def test_a_prior_too_large_for_memory_is_refused(cli, tmp_path, write_npz):
    rows = np.zeros((64, 512), np.float32)
    train = write_npz("prior.npz", audio=rows, video=rows)
    result = cli(
        "train-prior", "--train", train, "--out", tmp_path / "run", "--batch-size", "64",
        "--hidden-dim", "10000000",
    )  # fmt: skip
    assert_clean_failure(result, "training needs about", "--hidden-dim")
    assert not (tmp_path / "run").exists()


def test_batch_of_one_row_is_refused_before_compiling(cli, synthetic_files, tmp_path):
    result = cli(
        "train-clip", "--train", synthetic_files["train"], "--out", tmp_path / "run",
        "--batch-size", "1",
    )  # fmt: skip
    assert_clean_failure(result, "--batch-size 1: BatchNorm needs at least 2 rows")
    assert "compiled" not in result.err and not (tmp_path / "run").exists()


def test_a_batch_below_two_rows_per_device_is_refused(synthetic_files, tmp_path):
    small = ["--hidden-dim", "32", "--num-layers", "3", "--epochs", "1"]
    codes, err = run_in_process(
        [
            ["train-clip", "--train", synthetic_files["train"], "--out", tmp_path / "a",
             "--batch-size", "4", "--devices", "4", *small],
            ["train-clip", "--train", synthetic_files["train"], "--out", tmp_path / "b",
             "--batch-size", "8", "--devices", "4", *small],
        ]
    )  # fmt: skip
    assert codes == [2, 0], err
    assert "at least 2 rows per device (4 devices) to train; use --batch-size 8 or more" in err
    assert not (tmp_path / "a").exists()


LAYER_LIMIT = "at most 256: each layer is traced and compiled on its own"


@pytest.mark.parametrize("layers", ["257", "100000"])
def test_a_layer_count_that_would_compile_for_hours_is_refused_in_one_line(
    cli, synthetic_files, tmp_path, layers
):
    """Small enough for memory at width 32, so only the layer limit can refuse it."""
    result = cli(
        "train-clip", "--train", synthetic_files["train"], "--out", tmp_path / "run",
        "--hidden-dim", "32", "--num-layers", layers,
    )  # fmt: skip
    assert_clean_failure(result, "--num-layers", LAYER_LIMIT, f"got {layers}")
    spec = tmp_path / "spec.toml"
    spec.write_text(
        f'kind = "clip"\ntrain = "{synthetic_files["train"]}"\nepochs = 1\nhidden_dim = 32\n'
        f"[grid]\nnum_layers = [3, {layers}]\n"
    )
    result = cli("sweep", spec, "--out", tmp_path / "sweep")
    assert_clean_failure(result, f"num_layers must be {LAYER_LIMIT}", f"got {layers}")
    assert not (tmp_path / "run").exists() and not (tmp_path / "sweep").exists()


def test_the_layer_limit_itself_is_allowed():
    from experiments.cli.arguments import layer_count
    from experiments.sweep.spec import _check_value

    assert layer_count("256") == 256
    assert _check_value("num_layers", 256, int, "spec") == 256


@pytest.mark.parametrize(
    "axis, fragment",
    [
        ("hidden_dim = [32, 10000000]", "training needs about"),
        ("batch_size = [1, 64]", "--batch-size 1: BatchNorm needs at least 2 rows"),
    ],
)
def test_a_sweep_with_an_impossible_trial_is_refused_before_any_trains(
    cli, synthetic_files, tmp_path, axis, fragment
):
    spec = tmp_path / "spec.toml"
    base = {"epochs": "1", "num_layers": "3", "hidden_dim": "32", "batch_size": "64"}
    lines = [f"{name} = {value}" for name, value in base.items() if not axis.startswith(name)]
    spec.write_text(
        f'kind = "clip"\ntrain = "{synthetic_files["train"]}"\n'
        + "\n".join(lines)
        + f"\n[grid]\n{axis}\n"
    )
    result = cli("sweep", spec, "--out", tmp_path / "sweep")
    assert_clean_failure(result, fragment)
    assert not (tmp_path / "sweep").exists()
