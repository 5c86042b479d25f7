"""A sweep's group (``jaxclip.train.trials``) on small prior trials: each runner's lanes against
the trials' own single runs (the oracle: ``train_run``, bitwise where the layout writes each
trial's epoch out), which lanes an epoch runs, what a resume leaves alone, the compile line."""

import dataclasses
import functools
import json
import re
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxclip.errors import UserInputError
from jaxclip.train.checkpoint import load_checkpoint
from jaxclip.train.epoch import epoch_body
from jaxclip.train.run import train_run
from jaxclip.train.rundir import RUN_FILE, checkpoint_path, read_metrics
from jaxclip.train.trials import (
    AtOnce,
    InTurn,
    group_devices,
    hyper_arrays,
    is_finished,
    lane_padding,
    make_trial,
    train_trials,
    trial_dir,
)
from tests.test_run_kind import PRIOR, rows

DATA = rows(12, 5, 6)  # Three batches of 4.


def prior_with(lr: float, seed: int = 0):
    optim = dataclasses.replace(PRIOR.train_config.optim, learning_rate=lr)
    train = dataclasses.replace(PRIOR.train_config, optim=optim, seed=seed)
    return dataclasses.replace(PRIOR, train_config=train)


def trials_of(tmp_path, epochs=(2, 2), kind_of=lambda kind: kind):
    """Trial i: lr 1e-3 (i + 1), seed i, its own epoch count; ``kind_of`` may dress its kind."""
    return [
        make_trial(
            f"t{i}",
            kind_of(prior_with(1e-3 * (i + 1), seed=i)),
            tmp_path / f"t{i}",
            DATA,
            None,
            epochs=count,
            checkpoint_every=1,
        )
        for i, count in enumerate(epochs)
    ]


def alone(tmp_path, index: int, epochs: int = 2) -> dict:
    """Trial ``index``'s single run: what its lane must hold."""
    kind = prior_with(1e-3 * (index + 1), seed=index)
    return train_run(kind, tmp_path / f"alone{index}-{epochs}", DATA, None, epochs=epochs,
                     checkpoint_every=1, resume=False)  # fmt: skip


def assert_same(tree, reference):
    for got, want in zip(jax.tree.leaves(tree), jax.tree.leaves(reference), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def runner_of(layout, trials):
    make_body = functools.partial(epoch_body, PRIOR)
    states = [t.kind.init_state() for t in trials]
    data = {key: DATA[key] for key in ("audio", "video")}
    if layout is InTurn:
        return InTurn(make_body, states, trials, data, jax.devices()[0])
    return AtOnce(make_body, states, trials, data, jax.devices()[:1])


@pytest.mark.parametrize("layout", [InTurn, AtOnce])
def test_each_lane_is_its_trials_single_run(tmp_path, layout):
    trials = trials_of(tmp_path)
    runner = runner_of(layout, trials)
    runner.compile()
    for epoch in (1, 2):
        metrics, states = runner.advance(epoch, [True, True])
    assert [int(s["epoch"]) for s in states] == [2, 2]
    assert all(set(m) >= {"loss"} and len(m["loss"]) == 3 for m in metrics)  # A value a step.
    for index, state in enumerate(states):
        reference = alone(tmp_path, index)
        if layout is InTurn or runner.layout == "side by side":
            assert_same(state, reference)
        else:
            for got, want in zip(jax.tree.leaves(state), jax.tree.leaves(reference), strict=True):
                np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_in_turn_runs_no_inactive_trial(tmp_path):
    trials = trials_of(tmp_path)
    runner = runner_of(InTurn, trials)
    runner.compile()
    metrics, states = runner.advance(1, [False, True])
    assert metrics[0] is None and metrics[1] is not None
    assert [int(s["epoch"]) for s in states] == [0, 1]
    assert_same(states[0], trials[0].kind.init_state())


def test_at_once_keeps_a_trial_past_its_epochs_and_pads_nothing_on_one_device(tmp_path):
    trials = trials_of(tmp_path, epochs=(1, 2))
    runner = runner_of(AtOnce, trials)
    assert runner.limits.tolist() == [1, 2]
    runner.compile()
    runner.advance(1, [True, True])
    _, states = runner.advance(2, [False, True])  # Trial 0 computes but keeps its state.
    assert [int(s["epoch"]) for s in states] == [1, 2]
    assert_same(states[0], alone(tmp_path, 0, epochs=1))


def test_the_compile_line_names_the_layout_and_counts(tmp_path):
    assert runner_of(InTurn, trials_of(tmp_path, (1, 1))).compiled_what == (
        "one epoch of 2 trials (in turn on 1 cpu device)"
    )
    assert runner_of(AtOnce, trials_of(tmp_path, (1,))).compiled_what == (
        "one epoch of 1 trial (side by side on 1 cpu device)"
    )


def test_group_devices_takes_one_device_a_trial_at_most():
    devices = ["d0", "d1", "d2"]
    assert group_devices(devices, 2) == ["d0", "d1"]
    assert group_devices(devices, 5) == devices
    assert group_devices(devices, 0) == ["d0"]


@pytest.mark.parametrize("layout", [InTurn, AtOnce])
def test_an_epoch_takes_over_the_buffers_of_the_states_it_advances(tmp_path, layout):
    # The group's states are donated: its memory holds one copy of them, not two.
    runner = runner_of(layout, trials_of(tmp_path))
    runner.compile()
    before = [lane[0] for lane in runner.lanes] if layout is InTurn else [runner.stacked]
    runner.advance(1, [True, True])
    assert all(leaf.is_deleted() for leaf in jax.tree.leaves(before))


def test_a_group_is_padded_to_a_whole_number_of_lanes_per_device():
    assert [lane_padding(trials, 4) for trials in (1, 3, 4, 5, 8)] == [3, 1, 0, 3, 0]
    assert lane_padding(3, 2) == 1 and lane_padding(7, 1) == 0


def test_hyper_arrays_stack_each_trials_values():
    stacked = hyper_arrays([prior_with(1e-3), prior_with(3e-3)])
    assert set(stacked) == set(PRIOR.hyper_of())
    np.testing.assert_allclose(stacked["lr"], [1e-3, 3e-3])
    # Host arrays, typed as JAX types Python numbers: placing them is an explicit copy.
    assert stacked["lr"].shape == (2,) and isinstance(stacked["lr"], np.ndarray)
    assert {key: value.dtype for key, value in stacked.items()} == {
        key: jnp.asarray(value).dtype for key, value in PRIOR.hyper_of().items()
    }
    counted = hyper_arrays([types.SimpleNamespace(hyper_of=lambda: {"steps": 3, "lr": 0.5})] * 2)
    assert (counted["steps"].dtype, counted["lr"].dtype) == (np.int32, np.float32)


def test_a_trial_is_finished_when_its_run_says_so_or_it_diverged(tmp_path):
    (trial,) = trials_of(tmp_path, (2,))
    assert not is_finished(trial)  # Nothing there.
    train_trials([trial], DATA, resume=False, label="group")
    assert is_finished(trial)
    run_file = trial.run.path / RUN_FILE
    record = json.loads(run_file.read_text())
    run_file.write_text(json.dumps({**record, "epochs": 3}))
    assert not is_finished(trial)  # Finished, but at other epochs than asked.
    run_file.write_text(json.dumps({**record, "finished": False}))
    assert not is_finished(trial)
    run_file.write_text(json.dumps({**record, "finished": False, "diverged": {"epoch": 1}}))
    assert is_finished(trial)  # Training it again would only diverge again.
    run_file.write_text(json.dumps({**record, "finished": False, "stopped": {"epoch": 1}}))
    assert is_finished(trial)  # Its pruner's verdict stands.
    run_file.write_text("[]")
    assert not is_finished(trial)
    run_file.write_text(json.dumps(record))
    (trial.run.path / "checkpoints" / "last.npz").unlink()
    assert not is_finished(trial)


def test_a_resumed_group_trains_only_what_is_left(tmp_path, capsys):
    first = trials_of(tmp_path, (2, 2))
    assert [t.name for t in train_trials(first, DATA, resume=False, label="g")] == ["t0", "t1"]
    again = trials_of(tmp_path, (2, 2))
    assert train_trials(again, DATA, resume=True, label="g") == []
    longer = trials_of(tmp_path, (2, 3))
    capsys.readouterr()
    assert [t.name for t in train_trials(longer, DATA, resume=True, label="g")] == ["t1"]
    assert "one epoch of 1 trial" in capsys.readouterr().err
    assert [len(read_metrics(tmp_path / n)) for n in ("t0", "t1")] == [2, 3]
    state, _ = load_checkpoint(checkpoint_path(tmp_path / "t1"), jax.eval_shape(PRIOR.init_state))
    assert_same(state, alone(tmp_path, 1, epochs=3))  # Resumed, it is its single run still.


@dataclasses.dataclass(frozen=True)
class HeavyPrior(type(PRIOR)):
    """A small prior whose step claims the work that trains a group in turn on a CPU."""

    def step_flops(self) -> int:
        from jaxclip.train.cpu_layout import IN_TURN_FLOPS

        return IN_TURN_FLOPS


def heavy_trials(tmp_path, epochs=(2, 2)):
    return trials_of(tmp_path, epochs, lambda kind: HeavyPrior(**vars(kind)))


def test_a_group_of_heavy_steps_trains_in_turn_each_its_single_run(tmp_path, capsys):
    ends = []
    trials = heavy_trials(tmp_path)
    train_trials(trials, DATA, resume=False, label="heavy", on_epoch_end=ends.append)
    err = capsys.readouterr().err
    assert "heavy: compiled one epoch of 2 trials (in turn on 1 cpu device)" in err
    assert ends == [1, 2] and "best=t" in err
    template = jax.eval_shape(PRIOR.init_state)
    for index in (0, 1):
        state, _ = load_checkpoint(checkpoint_path(tmp_path / f"t{index}"), template)
        assert_same(state, alone(tmp_path, index))


def test_a_new_group_refuses_trial_folders_that_hold_runs(tmp_path):
    train_trials(trials_of(tmp_path, (1, 1)), DATA, resume=False, label="g")
    with pytest.raises(UserInputError, match="already exists and is not empty"):
        train_trials(trials_of(tmp_path, (2, 2)), DATA, resume=False, label="g")
    assert [len(read_metrics(tmp_path / n)) for n in ("t0", "t1")] == [1, 1]


def test_a_group_names_its_best_trial_on_the_bar(tmp_path, capsys):
    train_trials(trials_of(tmp_path, (1, 1)), DATA, resume=False, label="named")
    err = capsys.readouterr().err
    finals = [line for line in err.splitlines() if line.startswith("named: 1/1 epoch")]
    scores = {n: read_metrics(tmp_path / n)[0]["train_loss"] for n in ("t0", "t1")}
    best = min(scores, key=scores.get)
    assert finals and finals[-1].endswith(f"best={best} {scores[best]:.4f}")


def test_more_trials_than_fit_side_by_side_are_vmapped_each_close_to_its_single_run(tmp_path):
    from jaxclip.train.cpu_layout import MAX_SIDE_BY_SIDE

    count = MAX_SIDE_BY_SIDE + 1
    trials = trials_of(tmp_path, (1,) * count)
    runner = runner_of(AtOnce, trials)
    assert runner.layout == "vmapped"
    runner.compile()
    metrics, states = runner.advance(1, [True] * count)
    assert len(metrics) == len(states) == count
    for index in (0, count - 1):
        reference = alone(tmp_path, index, epochs=1)
        for got, want in zip(
            jax.tree.leaves(states[index]), jax.tree.leaves(reference), strict=True
        ):
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_retired_lanes_leave_the_program_once_half_of_it_is_idle(tmp_path):
    from jaxclip.train.cpu_layout import MAX_SIDE_BY_SIDE

    count = MAX_SIDE_BY_SIDE + 1  # Vmapped: its lanes' products are one batched product.
    short = count - count // 2  # Trials of one epoch: once they retire, half the lanes or more.
    trials = trials_of(tmp_path, (1,) * short + (3,) * (count - short))
    runner = runner_of(AtOnce, trials)
    runner.compile()
    first = runner.compiled
    runner.advance(1, [True] * count)
    for lane in range(short - 1):
        runner.retire(lane)
    runner.advance(2, [False] * short + [True] * (count - short))
    assert runner.members == list(range(count))  # More than half still go on: no re-forming.
    assert runner.compiled is first
    runner.retire(short - 1)
    metrics, states = runner.advance(3, [False] * short + [True] * (count - short))
    going_on = list(range(short, count))
    assert runner.members == going_on and runner.stacked["epoch"].shape == (len(going_on),)
    assert runner.compiled is not first  # The smaller program, compiled for it.
    assert metrics[:short] == [None] * short and all(m is not None for m in metrics[short:])
    assert [int(s["epoch"]) for s in states] == [1] * short + [3] * len(going_on)
    for lane, epochs in ((0, 1), (count - 1, 3)):  # Lane 0 kept from its last epoch.
        reference = alone(tmp_path, lane, epochs=epochs)
        for got, want in zip(
            jax.tree.leaves(states[lane]), jax.tree.leaves(reference), strict=True
        ):
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_a_side_by_side_group_formed_again_stays_bitwise_its_single_runs(tmp_path):
    trials = trials_of(tmp_path, (1, 1, 2))
    runner = runner_of(AtOnce, trials)
    assert runner.layout == "side by side"
    runner.compile()
    runner.advance(1, [True] * 3)
    runner.retire(0)
    runner.retire(1)
    _, states = runner.advance(2, [False, False, True])
    assert runner.members == [2] and runner.layout == "side by side"
    assert_same(states[0], alone(tmp_path, 0, epochs=1))
    assert_same(states[2], alone(tmp_path, 2))


def report_two_device_group() -> dict:
    """Run in a process with two CPU devices: three trials at once over both (one padded
    lane), then the last one alone once the others finish (the group formed again over both
    devices), under the host loop's transfer guard; against the same group on one device;
    what each input's layout is."""
    devices = jax.devices()[:2]
    make_body = functools.partial(epoch_body, PRIOR)
    data = {key: DATA[key] for key in ("audio", "video")}

    def layout(tree):
        return sorted({(len(leaf.sharding.device_set), str(getattr(leaf.sharding, "spec", "")))
                       for leaf in jax.tree.leaves(tree)})  # fmt: skip

    def trained(on):
        trials = [
            make_trial(
                f"t{i}",
                prior_with(1e-3 * (i + 1), seed=i),
                f"t{i}",  # Never opened: the runner is driven by hand.
                DATA,
                None,
                epochs=epochs,
                checkpoint_every=1,
            )  # fmt: skip
            for i, epochs in enumerate((2, 2, 3))
        ]
        runner = AtOnce(make_body, [t.kind.init_state() for t in trials], trials, data, on)
        runner.compile()
        seen = []
        with jax.transfer_guard(runner.transfers):
            for epoch in (1, 2, 3):
                if epoch == 3:
                    runner.retire(0)
                    runner.retire(1)
                _, states = runner.advance(epoch, [True, True, True][: 3 if epoch < 3 else 2])
                seen.append({"limits": runner.limits.tolist(), "stacked": layout(runner.stacked),
                             "hyper": layout(runner.hyper)})  # fmt: skip
        return runner, states, seen

    two, states, seen = trained(devices)
    _, reference, _ = trained(devices[:1])
    error = max(
        float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
        for got, want in zip(states, reference, strict=True)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True)
    )
    # Each device writes out its own trials: the program moves no lane between devices.
    collectives = re.findall(r"all-gather|all-reduce|all-to-all|collective-permute",
                             two.compiled.as_text())  # fmt: skip
    return {
        "error": error,
        "collectives": sorted(set(collectives)),
        "epochs": [int(s["epoch"]) for s in states],
        "members": two.members,
        "seen": seen,
        "data": layout(two.data),
    }


def test_a_group_at_once_over_two_devices_splits_its_trials_and_trains_as_one_device():
    from tests.conftest import run_python

    code = "import json; from tests.test_trials import report_two_device_group as r; "
    two = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    report, _ = run_python(code + "print(json.dumps(r()))", env_extra=two)
    assert report["error"] <= 1e-6 and report["collectives"] == [], report
    assert (report["epochs"], report["members"]) == ([2, 2, 3], [2]), report
    split, everywhere = [[2, "P('trials',)"]], [[2, "P()"]]
    three = {"limits": [2, 2, 3, 0], "stacked": split, "hyper": split}  # One padded lane.
    alone = {"limits": [3, 0], "stacked": split, "hyper": split}  # Formed again, padded.
    assert report["seen"] == [three, three, alone], report
    assert report["data"] == everywhere, report


def test_a_lone_heavy_trial_trains_in_turn_as_its_single_run(tmp_path):
    (trial,) = heavy_trials(tmp_path, (1,))
    train_trials([trial], DATA, resume=False, label="lone")
    state, _ = load_checkpoint(checkpoint_path(tmp_path / "t0"), jax.eval_shape(PRIOR.init_state))
    assert_same(state, alone(tmp_path, 0, epochs=1))


def test_a_trial_records_what_its_single_run_records(tmp_path):
    from jaxclip.data.pairs import fingerprint
    from jaxclip.train.run import run_record, validation_fingerprint

    val = rows(4, 5, 6, seed=1)
    trial = make_trial("t", PRIOR, tmp_path / "t", DATA, val, epochs=2, checkpoint_every=1,
                       tensorboard_dir=tmp_path / "tb")  # fmt: skip
    assert trial.run.record == run_record(PRIOR, DATA, fingerprint(DATA), fingerprint(val))
    assert trial.run.spec.tensorboard_dir == tmp_path / "tb"
    assert trial.run.spec.evaluate is not None and trial.epochs == 2
    given = make_trial("g", PRIOR, tmp_path / "g", DATA, None, epochs=1, checkpoint_every=1,
                       train_fingerprint="T", val_fingerprint="V")  # fmt: skip
    assert (given.run.record["data_fingerprint"], given.run.record["val_fingerprint"]) == ("T", "V")
    lone = make_trial("n", PRIOR, tmp_path / "n", DATA, None, epochs=1, checkpoint_every=1)
    assert lone.run.record["val_fingerprint"] == validation_fingerprint(None)


@pytest.mark.parametrize("heavy", [False, True])
def test_a_lane_its_judge_stops_records_why_and_the_others_train_on(tmp_path, heavy):
    trials = heavy_trials(tmp_path, (3, 3)) if heavy else trials_of(tmp_path, (3, 3))
    asked = []

    def judge(name, epoch, line):
        asked.append((name, epoch, line["train_loss"]))
        return "told to" if name == "t0" else None

    train_trials(trials, DATA, resume=False, label="judged", judge=judge)
    first, second = (json.loads((t.run.path / RUN_FILE).read_text()) for t in trials)
    assert first["stopped"] == {"epoch": 1, "why": "told to"} and not first["finished"]
    assert second["finished"] and "stopped" not in second
    losses = {t.name: [r["train_loss"] for r in read_metrics(t.run.path)] for t in trials}
    # Asked after each good epoch short of the last, with that epoch's line.
    assert asked == [("t0", 1, losses["t0"][0]), ("t1", 1, losses["t1"][0]),
                     ("t1", 2, losses["t1"][1])]  # fmt: skip


def test_a_trials_run_directory_lies_under_the_sweeps_trials_folder():
    assert trial_dir("sweeps/a", "t007") == Path("sweeps/a/trials/t007")
