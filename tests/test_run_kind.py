"""The training engine's one interface (``jaxclip.train.kind.RunKind``): what each kind of run
provides, what the engine makes of it (record, host-loop spec, epoch bookkeeping), that no
config ever holds a traced value, and that a sweep group's epochs run under the transfer
guard as a single run's do."""

import dataclasses
import inspect
import json
import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxclip import __version__
from jaxclip.clip.config import ClipConfig
from jaxclip.clip.run import ClipRun, clip_run_of, small_variant
from jaxclip.data.pairs import fingerprint
from jaxclip.errors import UserInputError
from jaxclip.nn.mapping import MappingConfig
from jaxclip.nn.optim import OptimConfig
from jaxclip.train.checkpoint import load_checkpoint, save_checkpoint
from jaxclip.train.config import TrainConfig, config_to_dict
from jaxclip.train.epoch import epoch_body
from jaxclip.train.kind import RunKind, bind_step
from jaxclip.train.run import fit_spec, load_run, run_record, train_run
from jaxclip.train.rundir import (
    RUN_FILE,
    DivergedEpoch,
    RunDir,
    checkpoint_path,
    read_metrics,
    write_run_record,
)
from jaxclip.train.trials import make_trial, train_trials
from prior.config import PriorConfig, PriorObjective
from prior.training import PriorRun, prior_run_of

CLIP = ClipRun(small_variant(ClipConfig(), hidden_dim=8, num_layers=2), TrainConfig(batch_size=4))
PRIOR = PriorRun(
    PriorConfig(input_dim=6, condition_dim=5, hidden_dim=8, latent_dim=3),
    PriorObjective(beta=0.5),
    TrainConfig(batch_size=4, optim=OptimConfig(learning_rate=2e-3, weight_decay=0.1)),
)


def rows(n: int, audio_dim: int, video_dim: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "audio": rng.normal(size=(n, audio_dim)).astype(np.float32),
        "video": rng.normal(size=(n, video_dim)).astype(np.float32),
    }


def interface_members() -> set[str]:
    methods = {name for name, _ in inspect.getmembers(RunKind) if not name.startswith("_")}
    return methods | set(RunKind.__annotations__)


@pytest.mark.parametrize("kind", [CLIP, PRIOR], ids=["clip", "prior"])
def test_each_kind_provides_every_member_of_the_interface(kind):
    members = interface_members()
    assert {"init_state", "make_step", "hyper_of", "evaluate", "record", "select_best"} <= members
    assert {name for name in members if not hasattr(kind, name)} == set()
    # Each member is the kind's own (a field, or defined on its class or a base of it such as
    # DeclaredSettings), not the Protocol's stub.
    bases = [cls for cls in type(kind).__mro__ if cls not in (object, RunKind)]
    own = {name for cls in bases for name in vars(cls)} | set(type(kind).__dataclass_fields__)
    assert members - own == set()


def test_each_kinds_settings_by_hand():
    assert (CLIP.name, CLIP.min_partial_rows, PRIOR.name, PRIOR.min_partial_rows) == (
        "clip",
        2,
        "prior",
        1,
    )
    assert CLIP.hyper_of() == {
        "lr": 1e-3,
        "weight_decay": 0.01,
        "clamp_logit_scale": False,
        "lr_multiplier": 0.01,
        "leaky_slope": 0.2,
    }
    assert PRIOR.hyper_of() == {"lr": 2e-3, "weight_decay": 0.1, "beta": 0.5}
    assert (CLIP.select_best(True), CLIP.select_best(False)) == (None, None)
    assert (PRIOR.select_best(True), PRIOR.select_best(False)) == ("val_loss", "train_loss")
    assert CLIP.describe({"params": {"logit_scale": jnp.float32(2.5)}}) == {"logit_scale": 2.5}
    assert PRIOR.describe({}) == {}
    assert "\x1fhidden_dim\x1f" in CLIP.advice and "\x1flatent_dim\x1f" in PRIOR.advice


def test_a_run_record_is_the_kinds_part_between_the_engines_fields():
    data = rows(6, 527, 512)
    record = run_record(CLIP, data)
    assert list(record) == [
        "kind",
        "version",
        "config",
        "data_fingerprint",
        "num_train",
        "finished",
    ]
    assert record == {
        "kind": "clip",
        "version": __version__,
        "config": {
            "model": config_to_dict(CLIP.config),
            "train": config_to_dict(CLIP.train_config),
        },
        "data_fingerprint": fingerprint(data),
        "num_train": 6,
        "finished": False,
    }
    assert run_record(CLIP, data, "given")["data_fingerprint"] == "given"
    data = rows(5, 5, 6)
    record = run_record(PRIOR, data)
    assert list(record)[-2:] == ["train_video_mean", "finished"]
    np.testing.assert_allclose(record["train_video_mean"], data["video"].mean(axis=0), rtol=1e-6)
    assert list(record["config"]) == ["model", "objective", "train"]
    # A record's config builds the kind again: what loading a finished run does.
    stored = json.loads(json.dumps(run_record(CLIP, rows(6, 527, 512))["config"]))
    assert clip_run_of(stored) == CLIP
    assert prior_run_of(json.loads(json.dumps(record["config"]))) == PRIOR


def test_the_host_loops_spec_reads_the_kind(tmp_path):
    original = dataclasses.replace(CLIP.train_config, recipe="original")
    data = rows(9, 527, 512)  # Two batches of 4 and a tail of 1.
    clip = ClipRun(CLIP.config, original)
    spec = fit_spec(
        clip, tmp_path, run_record(clip, data), data, None, epochs=3, checkpoint_every=2
    )
    # BatchNorm needs two rows: the 1-row tail is not trained.
    assert (spec.samples_per_epoch, spec.progress_label, spec.select_best) == (
        8,
        "train-clip",
        None,
    )
    assert (spec.epochs, spec.checkpoint_every, spec.learning_rate, spec.evaluate) == (
        3,
        2,
        1e-3,
        None,
    )
    assert spec.describe({"params": {"logit_scale": jnp.float32(1.5)}}) == {"logit_scale": 1.5}
    assert spec.identity == {
        "kind": "clip",
        "config": run_record(clip, data)["config"],
        "data_fingerprint": fingerprint(data),
    }
    prior = PriorRun(PRIOR.config, PRIOR.objective, original)
    data = rows(9, 5, 6)
    spec = fit_spec(
        prior, tmp_path, run_record(prior, data), data, data, epochs=1, checkpoint_every=1
    )
    assert (spec.samples_per_epoch, spec.progress_label, spec.select_best) == (
        9,
        "train-prior",
        "val_loss",
    )
    state = prior.init_state()
    assert set(spec.evaluate(state)) == {"val_loss", "val_kl", "val_mse", "val_kl_per_sample"}


def record_tracers(monkeypatch) -> list:
    """Every traced value any config dataclass is built with, from now on."""
    seen = []
    for config_class in (
        ClipConfig,
        MappingConfig,
        OptimConfig,
        TrainConfig,
        PriorConfig,
        PriorObjective,
    ):
        original = config_class.__init__

        def checked(self, *args, _original=original, **kwargs):
            values = list(args) + list(kwargs.values())
            seen.extend(v for v in values if isinstance(v, jax.core.Tracer))
            _original(self, *args, **kwargs)

        monkeypatch.setattr(config_class, "__init__", checked)
    return seen


@pytest.mark.parametrize(
    "kind, data", [(CLIP, rows(8, 527, 512)), (PRIOR, rows(8, 5, 6))], ids=["clip", "prior"]
)
def test_the_traced_hyperparameters_reach_the_step_without_a_config(monkeypatch, kind, data):
    seen = record_tracers(monkeypatch)
    jax.make_jaxpr(lambda x: MappingConfig(in_dim=x) and x)(1.0)
    assert len(seen) == 1  # The recorder sees a config built from a traced value.
    seen.clear()
    state, hyper = kind.init_state(), kind.hyper_of()
    data = jax.device_put(data)
    jaxpr = jax.make_jaxpr(lambda h: epoch_body(kind, h)(state, data))(hyper)
    assert seen == []
    # Each hyperparameter is an input the program reads, not a constant folded into it.
    assert len(jaxpr.jaxpr.invars) == len(jax.tree.leaves(hyper))
    used = {var for eqn in jaxpr.jaxpr.eqns for var in eqn.invars if not hasattr(var, "val")}
    assert set(jaxpr.jaxpr.invars) <= used


def test_a_traced_learning_rate_moves_the_weights_as_the_same_constant_does():
    data = jax.device_put(rows(8, 5, 6))
    state = PRIOR.init_state()
    constant, _ = jax.jit(epoch_body(PRIOR, PRIOR.hyper_of()))(state, data)
    traced = jax.jit(lambda s, h: epoch_body(PRIOR, h)(s, data))
    inputs, _ = traced(state, jax.tree.map(jnp.float32, PRIOR.hyper_of()))
    doubled, _ = traced(
        state, {**jax.tree.map(jnp.float32, PRIOR.hyper_of()), "lr": jnp.float32(4e-3)}
    )
    for a, b in zip(
        jax.tree.leaves(constant["params"]), jax.tree.leaves(inputs["params"]), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    moved = [
        float(jnp.max(jnp.abs(new - old)))
        for new, old in zip(
            jax.tree.leaves(doubled["params"]), jax.tree.leaves(state["params"]), strict=True
        )
    ]
    once = [
        float(jnp.max(jnp.abs(new - old)))
        for new, old in zip(
            jax.tree.leaves(inputs["params"]), jax.tree.leaves(state["params"]), strict=True
        )
    ]
    # Two Adam steps of a larger lr move every weight further (decay included).
    assert all(d > o for d, o in zip(moved, once, strict=True))


def test_a_run_directory_records_a_finite_epoch_and_only_the_held_best_of_a_diverged_one(tmp_path):
    data = rows(8, 5, 6)
    record = run_record(PRIOR, data)
    spec = fit_spec(PRIOR, tmp_path, record, data, None, epochs=4, checkpoint_every=3)
    (tmp_path / "checkpoints").mkdir()
    write_run_record(tmp_path, record)
    state, run = PRIOR.init_state(), RunDir(spec, record)
    line = run.record_epoch(1, {"loss": 2.0}, state, 0.5)
    assert line == {
        "epoch": 1,
        "train_loss": 2.0,
        "lr": 2e-3,
        "samples_per_s": 16.0,
        "epoch_seconds": 0.5,
    }
    assert read_metrics(tmp_path) == [line]
    assert run.best.meta == {"value": 2.0, "epoch": 1, "metric": "train_loss"}
    assert not checkpoint_path(tmp_path, "best").exists()  # Held until a checkpoint epoch.
    with pytest.raises(DivergedEpoch, match="epoch 2: training loss is nan"):
        run.record_epoch(2, {"loss": math.nan}, state, 0.5)
    assert read_metrics(tmp_path) == [line]  # Nothing of the diverged epoch.
    assert checkpoint_path(tmp_path, "best").is_file()  # The held best is kept.
    assert not checkpoint_path(tmp_path).exists()
    stored = json.loads((tmp_path / RUN_FILE).read_text())
    assert stored["diverged"] == {"epoch": 2, "metric": "train_loss", "value": "nan"}
    assert {k: v for k, v in stored.items() if k != "diverged"} == record


@pytest.mark.parametrize(
    "train_loss, validation, where",
    [
        (math.inf, {"val_loss": 1.0}, ("train_loss", "inf", "training loss is inf")),
        (-math.inf, {"val_loss": 1.0}, ("train_loss", "-inf", "training loss is -inf")),
        (1.0, {"val_loss": math.nan}, ("val_loss", "nan", "validation loss is nan")),
        (1.0, {"val_loss": math.inf, "val_a2v_r1": 0.0}, ("val_loss", "inf", "loss is inf")),
    ],
)
def test_an_infinite_loss_or_a_validation_loss_that_is_not_finite_diverges_an_epoch(
    tmp_path, train_loss, validation, where
):
    data = rows(8, 5, 6)
    record = run_record(PRIOR, data)
    spec = fit_spec(PRIOR, tmp_path, record, data, None, epochs=4, checkpoint_every=3)
    spec = dataclasses.replace(spec, evaluate=lambda state: validation)
    write_run_record(tmp_path, record)
    metric, value, message = where
    with pytest.raises(DivergedEpoch, match=message) as stop:
        RunDir(spec, record).record_epoch(3, {"loss": train_loss}, PRIOR.init_state(), 0.5)
    assert (stop.value.epoch, stop.value.metric) == (3, metric)
    assert read_metrics(tmp_path) == [] and not checkpoint_path(tmp_path).exists()
    stored = json.loads((tmp_path / RUN_FILE).read_text())
    assert stored["diverged"] == {"epoch": 3, "metric": metric, "value": value}


def test_finite_retrieval_scores_beside_a_finite_validation_loss_are_a_good_epoch(tmp_path):
    data = rows(8, 5, 6)
    record = run_record(PRIOR, data)
    spec = fit_spec(PRIOR, tmp_path, record, data, None, epochs=4, checkpoint_every=3)
    spec = dataclasses.replace(spec, evaluate=lambda state: {"val_loss": 0.5, "val_x": math.nan})
    line = RunDir(spec, record).record_epoch(1, {"loss": 1.0}, PRIOR.init_state(), 0.5)
    assert line["val_loss"] == 0.5 and read_metrics(tmp_path)[0]["epoch"] == 1


def test_a_group_trains_each_trial_to_its_own_epochs_and_finishes_it(tmp_path):
    data = rows(8, 527, 512)
    group = [
        make_trial(
            name,
            dataclasses.replace(
                CLIP, train_config=dataclasses.replace(CLIP.train_config, seed=seed)
            ),
            tmp_path / name,
            data,
            None,
            epochs=epochs,
            checkpoint_every=1,
        )
        for name, seed, epochs in (("a", 0, 3), ("b", 1, 2))
    ]
    trained = train_trials(group, data, resume=False, label="group")
    assert [t.name for t in trained] == ["a", "b"]
    assert [len(read_metrics(tmp_path / n)) for n in ("a", "b")] == [3, 2]
    assert json.loads((tmp_path / "b" / "run.json").read_text())["finished"] is True


def test_bind_step_hands_the_traced_values_to_adamw_and_the_run_precision_to_the_step():
    seen = {}

    def step(state, batch, key, mask=None, **bound):
        seen.update(bound, mask=mask)
        return state, {}

    train_config = TrainConfig(precision="bf16", optim=OptimConfig(learning_rate=9.0))
    hyper = {"lr": jnp.float32(0.5), "weight_decay": jnp.float32(0.25), "beta": 3.0}
    bound = bind_step(step, train_config, hyper, config="the model's")
    bound("state", "batch", "key", mask="rows")
    assert set(seen) == {"optimizer", "precision", "traced", "config", "mask"}
    assert (seen["precision"], seen["traced"], seen["config"], seen["mask"]) == (
        "bf16",
        hyper,
        "the model's",
        "rows",
    )
    # AdamW's first step is lr * (sign(g) + wd * p): 0.5 * (1 + 0.25 * 2), not the config's lr.
    params = {"w": jnp.float32(2.0)}
    optimizer = seen["optimizer"]
    updates, _ = optimizer.update({"w": jnp.float32(3.0)}, optimizer.init(params), params)
    assert float(updates["w"]) == pytest.approx(-0.75, rel=1e-6)


def small_prior_run(tmp_path, **options):
    """A 2-epoch prior run with validation in ``tmp_path / "run"``; (final state, data)."""
    data = rows(16, 5, 6)
    options = {"epochs": 2, "checkpoint_every": 1, "resume": False, **options}
    return train_run(PRIOR, tmp_path / "run", data, data, **options), data


def test_a_run_is_written_as_its_record_says_and_loads_back(tmp_path):
    state, data = small_prior_run(tmp_path, data_fingerprint="given")
    stored = json.loads((tmp_path / "run" / "run.json").read_text())
    # The validation set (here the training rows) is fingerprinted as the training set is.
    expected = run_record(PRIOR, data, "given", fingerprint(data))
    assert stored == {**expected, "epochs": 2, "finished": True}
    assert stored["val_fingerprint"] == fingerprint(data)
    assert [set(r) >= {"val_loss", "train_loss"} for r in read_metrics(tmp_path / "run")] == [
        True,
        True,
    ]
    kind, last, record = load_run(tmp_path / "run", "prior", prior_run_of, "last")
    assert (kind, record) == (PRIOR, stored)
    for ours, final in zip(jax.tree.leaves(last), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(ours, final)
    _, best, _ = load_run(tmp_path / "run", "prior", prior_run_of, "best")
    assert int(best["epoch"]) in (1, 2)
    with pytest.raises(UserInputError, match="is a 'prior' run, expected a 'clip' run"):
        load_run(tmp_path / "run", "clip", clip_run_of)
    with pytest.raises(UserInputError, match=r"run\.json: its config is not this tool's"):
        load_run(tmp_path / "run", "prior", lambda configs: PriorConfig(**configs["train"]))


def test_train_run_takes_its_placement_and_shows_the_kinds_warnings(tmp_path, capsys):
    with pytest.raises(UserInputError, match="only 1 cpu device"):
        train_run(PRIOR, tmp_path / "two", rows(8, 5, 6), None, epochs=1, checkpoint_every=1,
                  resume=False, devices=len(jax.devices()) + 1)  # fmt: skip
    assert not (tmp_path / "two").exists()
    # A budget below the dataset (704 B) streams it from the host, by default (auto)...
    small_prior_run(tmp_path, device_data_budget=400)
    err = capsys.readouterr().err
    assert "stays on the host and is streamed to the device in chunks of 1 steps" in err
    assert "train-prior: compiled " in err  # The loop's label: the command that trains.
    # ...and one below two batches (352 B) is refused, naming the field.
    with pytest.raises(UserInputError) as refused:
        small_prior_run(tmp_path / "b", device_data_budget=300, data_on="host")
    assert refused.value.fields == ("device_data_budget",)
    small_prior_run(tmp_path / "d", device_data_budget=400, data_on="device")
    assert "streamed" not in capsys.readouterr().err
    original = dataclasses.replace(CLIP.train_config, recipe="original")
    train_run(ClipRun(CLIP.config, original), tmp_path / "tail", rows(9, 527, 512), None,
              epochs=1, checkpoint_every=1, resume=False)  # fmt: skip
    out, err = capsys.readouterr()
    assert "warning: the last batch of each epoch would hold 1 row" in err
    assert "warning" not in out


def test_train_run_refuses_a_step_too_large_with_the_kinds_advice(tmp_path):
    huge = ClipRun(small_variant(ClipConfig(), hidden_dim=10**6, num_layers=10), CLIP.train_config)
    with pytest.raises(UserInputError) as refused:
        train_run(huge, tmp_path / "run", rows(8, 527, 512), None, epochs=1, checkpoint_every=1,
                  resume=False)  # fmt: skip
    assert refused.value.fields == ("hidden_dim", "num_layers", "batch_size")
    assert "more than the host's available memory" in str(refused.value)
    assert not (tmp_path / "run").exists()


def test_train_run_trains_replicated_state_and_writes_the_tensorboard(tmp_path):
    state = train_run(PRIOR, tmp_path / "run", rows(8, 5, 6), None, epochs=3, checkpoint_every=2,
                      resume=False, tensorboard_dir=tmp_path / "tb")  # fmt: skip
    everywhere = jax.sharding.PartitionSpec()
    for leaf in jax.tree.leaves(state):
        assert isinstance(leaf.sharding, jax.sharding.NamedSharding)
        assert leaf.sharding.spec == everywhere
    assert int(state["epoch"]) == 3
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert json.loads((tmp_path / "run" / "run.json").read_text())["epochs"] == 3


def test_load_run_reads_the_checkpoint_it_is_asked_for_last_by_default(tmp_path):
    trained, _ = small_prior_run(tmp_path)
    # ``best`` rewritten by hand as the initial state, so the two files surely differ.
    best = checkpoint_path(tmp_path / "run", "best")
    _, meta = load_checkpoint(best, jax.eval_shape(PRIOR.init_state))
    initial = PRIOR.init_state()
    save_checkpoint(best, initial, meta)
    for asked, want in (((), trained), (("best",), initial)):
        _, state, _ = load_run(tmp_path / "run", "prior", prior_run_of, *asked)
        for got, leaf in zip(jax.tree.leaves(state), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(got, leaf)


def test_the_library_entry_refuses_what_the_command_line_refuses(tmp_path):
    """``train_run`` from Python checks the data as ``train-prior`` does (``preflight``): a set
    smaller than one batch under the default recipe, before any run directory is made."""
    with pytest.raises(UserInputError) as refused:
        train_run(PRIOR, tmp_path / "run", rows(3, 5, 6), None, epochs=1, checkpoint_every=1,
                  resume=False)  # fmt: skip
    assert str(refused.value) == (
        "the training set: 3 samples is fewer than one batch of 4; lower batch_size or add data "
        "(or recipe original, which trains a partial batch)"
    )
    assert not (tmp_path / "run").exists()
    original = dataclasses.replace(
        PRIOR, train_config=dataclasses.replace(PRIOR.train_config, recipe="original")
    )
    from jaxclip.train.run import preflight

    assert preflight(original, rows(3, 5, 6), jax.local_devices()[:1]) == ()
    with pytest.raises(UserInputError, match="0 samples; training needs at least 1"):
        preflight(original, rows(0, 5, 6), jax.local_devices()[:1], source="x.npz")


def test_preflight_asks_each_kind_for_its_own_partial_rows_and_counts_one_copy():
    from jaxclip.train.run import preflight

    original = dataclasses.replace(CLIP.train_config, recipe="original")
    clip = dataclasses.replace(CLIP, train_config=original)
    with pytest.raises(UserInputError) as refused:  # The CLIP kind's loss needs 2 rows.
        preflight(clip, rows(1, 527, 512), jax.local_devices()[:1], source="x.npz")
    assert str(refused.value) == "x.npz: 1 samples; training needs at least 2"
    # A device that holds one step of the prior exactly, as the memory check counts it.
    limit = sum(PRIOR.step_estimate().values())
    device = types.SimpleNamespace(
        platform="gpu", process_index=0, memory_stats=lambda: {"bytes_limit": limit}
    )
    assert preflight(PRIOR, rows(8, 5, 6), [device]) == ()
    with pytest.raises(UserInputError, match="for 2 trials"):
        preflight(PRIOR, rows(8, 5, 6), [device], copies=2)
