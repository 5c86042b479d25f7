"""Data parallel over devices: 4 CPU devices train what one device trains."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from jaxclip.train.checkpoint import META_KEY
from jaxclip.train.rundir import checkpoint_path
from tests.conftest import SMALL_NET, SMALL_PRIOR, assert_clean_failure, run_python

ROOT = Path(__file__).resolve().parents[1]
FOUR = {"env_extra": {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}}
# Runs CLI invocations one after another in one process; prints their exit codes as JSON.
RUNNER = """
import json, sys
from experiments.main import main
codes = []
for args in json.loads(sys.argv[1]):
    try:
        codes.append(main(args))
    except SystemExit as exit_:
        codes.append(exit_.code)
print(json.dumps(codes))
"""


def run_in_process(invocations):
    invocations = json.dumps([[str(a) for a in args] for args in invocations])
    return run_python(RUNNER, invocations, **FOUR)


def params_of(run_dir) -> dict:
    """Parameters, BatchNorm statistics, the key and the epoch; not the optimizer moments
    (the second moment of a near-zero gradient amplifies rounding far beyond the params)."""
    with np.load(checkpoint_path(run_dir)) as checkpoint:
        return {
            k: checkpoint[k]
            for k in checkpoint.files
            if k != META_KEY and not k.startswith("['opt_state']")
        }


def assert_close(ours: dict, theirs: dict, rtol=1e-5, leaf_rtol=None):
    """All float parameters together within ``rtol`` (relative), each leaf within
    ``leaf_rtol`` (default ``rtol``); everything else equal."""
    assert ours.keys() == theirs.keys()
    errors, scales = [], []
    for key in ours:
        if ours[key].dtype.kind != "f":
            np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)
            continue
        scale = max(float(np.linalg.norm(theirs[key])), 1e-12)
        error = float(np.linalg.norm(ours[key].astype(np.float64) - theirs[key]))
        assert error <= (leaf_rtol or rtol) * scale, (key, error / scale)
        errors.append(error**2)
        scales.append(scale**2)
    assert sum(errors) ** 0.5 <= rtol * sum(scales) ** 0.5


@pytest.fixture(scope="module")
def runs(tmp_path_factory, synthetic_files):
    """train-clip and train-prior, each on 1 and 4 of 4 devices, and resumed across counts."""
    root = tmp_path_factory.mktemp("devices")
    train = synthetic_files["train"]

    def clip(out, devices, epochs, *extra):
        return [
            "train-clip", "--train", train, "--out", root / out, "--epochs", epochs,
            "--batch-size", "64", *SMALL_NET, "--devices", devices, "--checkpoint-every", "1",
            *extra,
        ]  # fmt: skip

    def prior(out, devices, epochs, *extra):
        return [
            "train-prior", "--train", root / "pairs.npz", "--out", root / out,
            "--epochs", epochs, *SMALL_PRIOR, "--devices", devices, *extra,
        ]  # fmt: skip

    original = ["--recipe", "original", "--batch-size", "96"]  # 512 rows: a 32-row tail.
    invocations = [
        clip("clip1", 1, 2),
        clip("clip4", 4, 2),
        clip("clip_orig1", 1, 2, *original),
        clip("clip_orig4", 4, 2, *original),
        clip("clip_moved", 4, 1),
        clip("clip_moved", 2, 2, "--resume"),
        ["prior-data", "--clip", root / "clip1", "--data", train, "--out", root / "pairs.npz"],
        prior("prior1", 1, 2),
        prior("prior4", 4, 2),
        prior("prior_moved", 4, 1),
        prior("prior_moved", 1, 2, "--resume"),
    ]
    codes, stderr = run_in_process(invocations)
    assert codes == [0] * len(invocations), stderr
    return root


# One CPU device runs the prior's step on two row groups side by side (prior.training), a
# batch split over devices does not: the same sums, rounded in other orders. Adam normalises
# the near-zero gradients of the LayerNorm biases (norms ~6e-3), which then differ by ~3e-5
# of their own size, while the parameters as a whole stay within ~2e-7.
# The original recipe's masked 32-row tail (8 rows a device) does the same to the BatchNorm
# biases of the AV-CLIP: ~1.0e-5 of their size on an AMD EPYC (Zen 4), the whole within 1e-5.
LEAF_RTOL = {"prior": 1e-4, "clip_orig": 3e-5}


@pytest.mark.parametrize("kind", ["clip", "clip_orig", "prior"])
def test_four_devices_train_what_one_device_trains(runs, kind):
    ours, theirs = params_of(runs / f"{kind}4"), params_of(runs / f"{kind}1")
    assert_close(ours, theirs, leaf_rtol=LEAF_RTOL.get(kind))


@pytest.mark.parametrize("kind", ["clip", "prior"])
def test_resume_works_across_a_change_of_device_count(runs, kind):
    ours, theirs = params_of(runs / f"{kind}_moved"), params_of(runs / f"{kind}1")
    assert_close(ours, theirs, leaf_rtol=LEAF_RTOL.get(kind))
    lines = (runs / f"{kind}_moved" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["epoch"] for line in lines] == [1, 2]


def test_bad_device_counts_are_refused(cli, synthetic_files, tmp_path):
    base = ["train-clip", "--train", synthetic_files["train"], *SMALL_NET, "--batch-size", "64"]
    result = cli(*base, "--out", tmp_path / "a", "--devices", "2")
    assert_clean_failure(result, "--devices 2", "only 1 cpu device is present")
    assert not (tmp_path / "a").exists()
    invocation = [*base, "--out", tmp_path / "b", "--devices", "4", "--batch-size", "66"]
    codes, stderr = run_in_process([invocation])
    assert codes == [2]
    errors = [line for line in stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in stderr, stderr
    assert "--batch-size 66 is not divisible by the 4 devices" in errors[0]
    assert "64 or 68" in errors[0]
    assert not (tmp_path / "b").exists()


SHARDED_PROGRAM = """
import json
import jax.numpy as jnp
from jaxclip.clip.run import small_variant
from jaxclip.clip.training import init_clip_train_state
from jaxclip.clip.run import ClipRun
from jaxclip.train.runners import make_epoch
from jaxclip.clip.config import ClipConfig
from jaxclip.train.config import TrainConfig
from jaxclip.parallel.devices import batch_sharding, data_mesh
mesh = data_mesh(4)
config = small_variant(ClipConfig(), hidden_dim=32, num_layers=3)
train_config = TrainConfig(batch_size=64)
state = init_clip_train_state(config, train_config)
data = {"audio": jnp.ones((128, 527)), "video": jnp.ones((128, 512))}
epoch = make_epoch(ClipRun(config, train_config), batch_sharding=batch_sharding(mesh))
text = epoch.lower(state, data).compile().as_text()
# Streamed from the host, each chunk's batch lands split over the devices too (white box: the
# streamed epoch's own placement of a chunk of one step).
import numpy as np
streamed = make_epoch(ClipRun(config, train_config), batch_sharding=batch_sharding(mesh),
                      host_chunk_steps=1)
chunk = streamed._put({k: np.asarray(v) for k, v in data.items()}, np.zeros((1, 64), int))
shards = sorted({s.data.shape for s in chunk["audio"].addressable_shards})
print(json.dumps({"all_reduce": "all-reduce" in text, "quarter_batch": "f32[16,527]" in text,
                  "whole_batch": "f32[64,527]" in text, "streamed_shards": shards}))
"""


def test_the_batch_is_split_over_the_devices():
    # The oracle above is the math; this checks that the work really is split: XLA's SPMD
    # program holds a quarter of the batch per device and all-reduces across them.
    found, _ = run_python(SHARDED_PROGRAM, **FOUR)
    assert found == {
        "all_reduce": True,
        "quarter_batch": True,
        "whole_batch": False,
        "streamed_shards": [[1, 16, 527]],
    }, found


# Pins the process to its first core, then asks for the default split and for 3 devices in
# fresh interpreters; prints the device counts it got.
SPLIT = """
import json, os, subprocess, sys
code = "from jaxclip.parallel.devices import split_cpu_into_devices as s; print(s({}))"
first_core = lambda: os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
counts = {}
for count in ("", "3"):
    out = subprocess.run([sys.executable, "-c", code.format(count)], preexec_fn=first_core,
                         capture_output=True, text=True, check=True)
    counts[count or "default"] = int(out.stdout.split()[-1])
print(json.dumps(counts))
"""
SPLIT_BY_DEFAULT = "from jaxclip.parallel.devices import split_cpu_into_devices as s; print(s())"


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs CPU affinity")
def test_the_cpu_splits_into_one_device_per_usable_core_or_as_asked():
    counts, _ = run_python(SPLIT, env_extra={"XLA_FLAGS": ""})
    assert counts == {"default": 1, "3": 3}


def test_a_chosen_device_count_and_a_started_backend_are_left_alone():
    import jax

    from jaxclip.parallel.devices import split_cpu_into_devices

    # This process's backend is up (one CPU device, tests/conftest.py): a split changes nothing.
    assert split_cpu_into_devices(4) == len(jax.devices("cpu")) == 1
    count, _ = run_python(SPLIT_BY_DEFAULT, **FOUR)
    assert count == 4  # XLA_FLAGS's count, not one per core.
