"""Sizes that cannot train are refused before anything is allocated or compiled: the memory
estimate against the real initialised state, and the refusals through the CLI."""

import time

import jax
import numpy as np
import pytest

from experiments.sweep.kinds import kind_from_settings
from experiments.sweep.spec import TABLES
from jaxclip.clip.run import clip_step_estimate
from jaxclip.clip.training import init_clip_train_state
from jaxclip.memory import ADAM_COPIES
from prior.training import init_prior_train_state, prior_step_estimate
from tests.conftest import assert_clean_failure
from tests.test_devices import run_in_process

DEFAULTS = {kind: table.default_values() for kind, table in TABLES.items()}


def sized(kind: str, **sizes):
    """The model config and train config of a default ``kind`` run with other ``sizes``."""
    run = kind_from_settings(kind, {**DEFAULTS[kind], **sizes})
    return run.config, run.train_config


def parameter_count(state) -> int:
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(state["params"]))


@pytest.mark.parametrize("hidden, layers", [(32, 3), (48, 5), (1024, 10)])
def test_the_clip_estimate_counts_the_parameters_that_init_makes(hidden, layers):
    config, train_config = sized("clip", hidden_dim=hidden, num_layers=layers)
    real = jax.eval_shape(lambda: init_clip_train_state(config, train_config))
    estimate = clip_step_estimate(config, 256)
    assert estimate["gradients"] == 4 * parameter_count(real)
    assert estimate["state"] == ADAM_COPIES * estimate["gradients"]
    # Per net, the layers' inputs and outputs: in + out + 2 * hidden * (layers - 1).
    widths = (527 + 512) + (512 + 512) + 2 * 2 * hidden * (layers - 1)
    assert estimate["activations"] == 2 * 4 * 256 * widths + 4 * 4 * 256 * 256


@pytest.mark.parametrize("hidden, latent", [(32, 8), (256, 256), (512, 512)])
def test_the_prior_estimate_counts_the_parameters_that_init_makes(hidden, latent):
    config, train_config = sized("prior", hidden_dim=hidden, latent_dim=latent)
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
    from experiments.sweep.spec import checked_value
    from jaxclip.clip.run import CLIP_SETTINGS

    assert CLIP_SETTINGS["num_layers"].parsed("256") == 256
    assert checked_value(CLIP_SETTINGS, "num_layers", 256, "spec:") == 256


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


# In a process of two CPU devices: a CLIP trial that takes over half the host's memory fits
# alone, and two of them do not, though each device holds one: CPU devices share the host.
SHARED_HOST_MEMORY = """
import json
import jax
import numpy as np
from experiments.sweep.kinds import kind_from_settings
from experiments.sweep.kinds import check_group
from experiments.sweep.spec import TABLES
from jaxclip.errors import UserInputError
from jaxclip.memory import device_memory_bytes, needed_bytes

devices = jax.local_devices()
available = device_memory_bytes(devices[0])
settings = {**TABLES["clip"].default_values(), "num_layers": 4, "batch_size": 64}
hidden = 256
while True:
    kind = kind_from_settings("clip", {**settings, "hidden_dim": hidden})
    one = needed_bytes(kind.step_estimate(), 1, 1)
    if one > 0.6 * available:
        break
    hidden = int(hidden * 1.05) + 1
train = {"audio": np.zeros((128, 527), np.float32), "video": np.zeros((128, 512), np.float32)}
check_group(kind, train, 1)
try:
    check_group(kind, train, 2)
    refused = None
except UserInputError as error:
    refused = str(error)
print(json.dumps({"devices": len(devices), "share": one / available, "refused": refused}))
"""


def test_a_groups_memory_on_several_cpu_devices_counts_every_trial_of_the_host():
    from tests.conftest import run_python

    two = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    result, _ = run_python(SHARED_HOST_MEMORY, env_extra=two)
    assert result["devices"] == 2 and 0.6 < result["share"] < 0.7
    assert "for 2 trials" in result["refused"]
    assert "more than the host's available memory" in result["refused"]
