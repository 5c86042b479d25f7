import dataclasses
import re

import jax
import numpy as np
import pytest

from jaxclip.clip.config import ClipConfig
from jaxclip.clip.run import ClipRun, small_variant, train_clip_run
from jaxclip.clip.training import init_clip_train_state
from jaxclip.data.synth import synthesize
from jaxclip.errors import TrainingDivergedError
from jaxclip.train.checkpoint import read_checkpoint
from jaxclip.train.config import TrainConfig
from jaxclip.train.rundir import checkpoint_path, read_metrics
from jaxclip.train.runners import make_epoch
from tests.step_kind import StepKind

CONFIG = small_variant(ClipConfig(), hidden_dim=32, num_layers=3)
TRAIN = TrainConfig(batch_size=64)


@pytest.fixture(scope="module")
def data():
    return synthesize(300, seed=5)


def test_step_traces_once_across_epochs(data):
    traces = []
    kind = ClipRun(CONFIG, TRAIN)
    step = kind.make_step(kind.hyper_of())

    def counting_step(state, batch, key):
        traces.append(1)  # Python side effects run only while tracing.
        return step(state, batch, key)

    run_epoch = make_epoch(StepKind(counting_step, TRAIN))
    state = init_clip_train_state(CONFIG, TRAIN)
    device_data = jax.device_put({"audio": data["audio"], "video": data["video"]})
    for _ in range(3):
        state, metrics = run_epoch(state, device_data)
    assert len(traces) == 1
    assert metrics["loss"].shape == (300 // 64,)  # The last partial batch is dropped.
    assert int(state["epoch"]) == 3


def test_epoch_runs_under_disallowed_transfers(data):
    run_epoch = make_epoch(ClipRun(CONFIG, TRAIN))
    state = init_clip_train_state(CONFIG, TRAIN)
    device_data = jax.device_put({"audio": data["audio"], "video": data["video"]})
    state, _ = run_epoch(state, device_data)
    with jax.transfer_guard("disallow"):
        state, metrics = run_epoch(state, device_data)
    assert np.isfinite(jax.device_get(metrics["loss"])).all()


def _loop_weight_copies(compiled_text: str) -> int:
    """Copies of a loop-carried (get-tuple-element) matrix in XLA's optimised HLO."""
    return len(re.findall(r"= f32\[\d+,\d+\]\{[\d,]+\} copy\(%get-tuple-element", compiled_text))


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the CPU backend's copy insertion")
def test_float32_epoch_updates_the_weights_in_place(data):
    # The float32 backward reads the weights that the update overwrites; unless every update
    # waits for the whole backward (optim.after_every_gradient), XLA copies each weight
    # every step. A 3-layer net has a weight copy for each layer with an input gradient.
    run_epoch = make_epoch(ClipRun(CONFIG, TRAIN))
    state = init_clip_train_state(CONFIG, TRAIN)
    device_data = jax.device_put({"audio": data["audio"], "video": data["video"]})
    text = run_epoch.lower(state, device_data).compile().as_text()
    assert "while" in text  # The epoch is a loop, so in-place updates are at stake.
    assert _loop_weight_copies(text) == 0


def final_arrays(run_dir):
    return read_checkpoint(checkpoint_path(run_dir))[0]


def test_resume_after_interruption_is_bitwise_identical(tmp_path, data):
    kwargs = dict(epochs=5, checkpoint_every=2)
    train_clip_run(tmp_path / "whole", CONFIG, TRAIN, data, data, resume=False, **kwargs)

    def interrupt(epoch):
        if epoch == 3:  # After the epoch-2 checkpoint, before the next one.
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_clip_run(
            tmp_path / "cut",
            CONFIG,
            TRAIN,
            data,
            data,
            resume=False,
            on_epoch_end=interrupt,
            **kwargs,
        )
    meta = read_checkpoint(checkpoint_path(tmp_path / "cut"))[1]
    assert meta["epoch"] == 2 and meta["config"]["train"]["batch_size"] == 64
    assert len(meta["data_fingerprint"]) == 32
    train_clip_run(tmp_path / "cut", CONFIG, TRAIN, data, data, resume=True, **kwargs)

    whole, cut = final_arrays(tmp_path / "whole"), final_arrays(tmp_path / "cut")
    assert whole.keys() == cut.keys()
    for key in whole:
        np.testing.assert_array_equal(whole[key], cut[key], err_msg=key)
    assert [r["epoch"] for r in read_metrics(tmp_path / "cut")] == [1, 2, 3, 4, 5]
    assert [r["train_loss"] for r in read_metrics(tmp_path / "cut")] == [
        r["train_loss"] for r in read_metrics(tmp_path / "whole")
    ]


def test_non_finite_loss_stops_and_keeps_last_good_checkpoint(tmp_path, data):
    exploding = dataclasses.replace(
        TRAIN, optim=dataclasses.replace(TRAIN.optim, learning_rate=1e32)
    )
    with pytest.raises(TrainingDivergedError, match="last good checkpoint"):
        train_clip_run(
            tmp_path / "run",
            CONFIG,
            exploding,
            data,
            None,
            epochs=50,
            checkpoint_every=1,
            resume=False,
        )
    arrays, meta = read_checkpoint(checkpoint_path(tmp_path / "run"))
    assert all(np.isfinite(a).all() for a in arrays.values() if a.dtype.kind == "f")
    assert meta["epoch"] == len(read_metrics(tmp_path / "run"))
