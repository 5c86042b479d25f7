"""A run directory's life (``jaxclip.train.rundir.RunDir``) in a temporary folder, with a
hand-made state: what a new run holds before its first epoch, what a resume reads and
rewrites, what a process other than process 0 leaves alone, and the TensorBoard log."""

import json
import time

import jax
import jax.numpy as jnp
import pytest

from jaxclip.errors import UserInputError
from jaxclip.train.checkpoint import load_checkpoint, save_checkpoint
from jaxclip.train.rundir import (
    FitSpec,
    RunDir,
    checkpoint_path,
    read_metrics,
    run_identity,
    write_metrics,
)

RECORD = {"kind": "stand-in", "config": {"width": 2}, "data_fingerprint": "f", "finished": False}
TEMPLATE = {"key": jnp.zeros(2, jnp.uint32), "epoch": jnp.int32(0), "w": jnp.zeros(2)}


def state_at(epoch: int) -> dict:
    return {
        "key": jnp.zeros(2, jnp.uint32),
        "epoch": jnp.int32(epoch),
        "w": jnp.full(2, epoch, jnp.float32),
    }


def run_in(run_dir, epochs=4, **fields) -> RunDir:
    spec = FitSpec(run_dir, epochs, 2, 8, 1e-3, identity=run_identity(RECORD), **fields)
    return RunDir(spec, RECORD)


def stored(run_dir) -> dict:
    return json.loads((run_dir / "run.json").read_text())


def trained(tmp_path, epochs_done=3):
    """A run of 4 epochs stopped after ``epochs_done``, its last checkpoint at epoch 2."""
    run = run_in(tmp_path / "run")
    with run.open(lambda: state_at(0), resume=False):
        for epoch in range(1, epochs_done + 1):
            run.record_epoch(epoch, {"loss": 1.0 / epoch}, state_at(epoch), 0.5)
    return run


def test_a_new_run_holds_its_record_an_epoch_0_checkpoint_and_no_metrics(tmp_path):
    run = run_in(tmp_path / "deeper" / "run")
    with run.open(lambda: state_at(0), resume=False) as state:
        assert int(state["epoch"]) == 0
        assert stored(run.path) == {**RECORD, "epochs": 4, "finished": False}
        assert read_metrics(run.path) == []
        _, meta = load_checkpoint(checkpoint_path(run.path), TEMPLATE)
        assert meta == {**run_identity(RECORD), "epoch": 0, "best": {}}
        assert (run.path / ".lock").is_file()
    assert sorted(p.name for p in run.path.parent.iterdir()) == ["run"]  # No staging left.


def test_a_new_run_refuses_a_folder_that_holds_something(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "notes.txt").write_text("mine")
    with pytest.raises(
        UserInputError, match="already exists and is not empty; pass resume to continue it"
    ):
        with run_in(tmp_path / "run").open(lambda: state_at(0), resume=False):
            pass
    assert [p.name for p in (tmp_path / "run").iterdir()] == ["notes.txt"]


def test_a_resume_reads_last_and_drops_the_metrics_after_it(tmp_path):
    trained(tmp_path)  # Epochs 1-3 recorded, last at epoch 2.
    run = run_in(tmp_path / "run")
    with run.open(lambda: state_at(0), resume=True) as state:
        assert int(state["epoch"]) == 2 and state["w"].tolist() == [2.0, 2.0]
        assert [r["epoch"] for r in read_metrics(run.path)] == [1, 2]
        assert run.saved_epoch == 2
        assert stored(run.path)["finished"] is False
    assert run.best.meta == {}  # No metric to keep a best of.


def test_a_resume_keeps_the_best_its_checkpoint_names_and_drops_an_old_divergence(tmp_path):
    run = run_in(tmp_path / "run", select_best="train_loss")
    with run.open(lambda: state_at(0), resume=False):
        run.record_epoch(1, {"loss": 0.5}, state_at(1), 0.5)
        run.record_epoch(2, {"loss": 0.7}, state_at(2), 0.5)
        with pytest.raises(Exception, match="training loss is nan"):
            run.record_epoch(3, {"loss": float("nan")}, state_at(3), 0.5)
    assert "diverged" in stored(run.path)
    again = run_in(tmp_path / "run", select_best="train_loss")
    with again.open(lambda: state_at(0), resume=True):
        assert again.best.meta == {"value": 0.5, "epoch": 1, "metric": "train_loss"}
        assert "diverged" not in stored(run.path)


def test_a_resume_may_not_shrink_the_run(tmp_path):
    trained(tmp_path, epochs_done=4)
    with pytest.raises(UserInputError, match="epochs 3 is fewer than the 4 epochs"):
        with run_in(tmp_path / "run", epochs=3).open(lambda: state_at(0), resume=True):
            pass
    assert stored(tmp_path / "run")["epochs"] == 4  # Refused before anything changed.


def test_a_resume_refuses_a_checkpoint_of_another_run(tmp_path):
    trained(tmp_path)
    other = {**run_identity(RECORD), "config": {"width": 3}, "epoch": 2, "best": {}}
    save_checkpoint(checkpoint_path(tmp_path / "run"), state_at(2), other)
    with pytest.raises(UserInputError, match="this checkpoint belongs to another run"):
        with run_in(tmp_path / "run").open(lambda: state_at(0), resume=True):
            pass


def test_a_process_other_than_process_0_writes_nothing(tmp_path):
    run = RunDir(run_in(tmp_path / "new").spec, RECORD, main=False)
    with run.open(lambda: state_at(7), resume=False) as state:
        assert int(state["epoch"]) == 7
    assert not (tmp_path / "new").exists()
    trained(tmp_path)
    before = (tmp_path / "run" / "metrics.jsonl").read_text()
    reader = RunDir(run_in(tmp_path / "run").spec, RECORD, main=False)
    with reader.open(lambda: state_at(0), resume=True) as state:
        assert int(state["epoch"]) == 2
    assert (tmp_path / "run" / "metrics.jsonl").read_text() == before  # Epoch 3 still there.
    assert RunDir(reader.spec, RECORD).main  # This process is process 0.


def test_checkpoints_fall_every_few_epochs_and_at_the_end(tmp_path):
    run = run_in(tmp_path / "run", epochs=5)
    assert [e for e in range(1, 6) if run.is_checkpoint_epoch(e)] == [2, 4, 5]


def test_finish_marks_the_record_finished_at_its_epochs(tmp_path):
    run = trained(tmp_path, epochs_done=4)
    run.finish()
    assert stored(run.path) == {**RECORD, "epochs": 4, "finished": True}


def test_the_tensorboard_log_starts_at_the_epoch_after_last(tmp_path):
    pytest.importorskip("tensorboardX")
    from tests.test_tensorboard import read_scalars

    board = tmp_path / "tb"
    run = run_in(tmp_path / "run", tensorboard_dir=board)
    with run.open(lambda: state_at(0), resume=False):
        for epoch in (1, 2, 3):
            run.record_epoch(epoch, {"loss": float(epoch)}, state_at(epoch), 0.5)
    assert run.scalars is None  # Closed with the run.
    time.sleep(1.1)  # An event file is named by its second: the resume's is a second one.
    again = run_in(tmp_path / "run", tensorboard_dir=board)
    with again.open(lambda: state_at(0), resume=True):
        again.record_epoch(3, {"loss": 30.0}, state_at(3), 0.5)
    shown = read_scalars(board)
    assert sorted(shown) == [1, 2, 3] and shown[3]["train_loss"] == [30.0]  # Epoch 3 once.


def test_the_run_and_best_files_are_the_documented_names(tmp_path):
    assert checkpoint_path(tmp_path) == tmp_path / "checkpoints" / "last.npz"
    assert checkpoint_path(tmp_path, "best") == tmp_path / "checkpoints" / "best.npz"
    write_metrics(tmp_path, [{"epoch": 1, "x": float("inf")}])
    assert (tmp_path / "metrics.jsonl").read_text() == '{"epoch": 1, "x": null}\n'
    assert jax.tree.structure(state_at(0)) == jax.tree.structure(TEMPLATE)


def refusal(call) -> str:
    with pytest.raises(UserInputError) as refused:
        call()
    return str(refused.value)


def test_a_resume_is_refused_in_one_line_for_each_thing_that_differs(tmp_path):
    from jaxclip.train.rundir import NO_VALIDATION, prepare_resume, write_run_record

    run_dir = tmp_path / "run"
    assert refusal(lambda: prepare_resume(run_dir, RECORD)) == (
        f"{run_dir}: resume needs a run directory with a checkpoint"
    )
    trained(tmp_path)
    (run_dir / "checkpoints" / "last.npz").rename(run_dir / "kept.npz")
    assert "needs a run directory with a checkpoint" in refusal(
        lambda: prepare_resume(run_dir, RECORD)
    )
    (run_dir / "kept.npz").rename(run_dir / "checkpoints" / "last.npz")
    (run_dir / "run.json").rename(run_dir / "kept.json")
    assert "needs a run directory with a checkpoint" in refusal(
        lambda: prepare_resume(run_dir, RECORD)
    )
    (run_dir / "kept.json").rename(run_dir / "run.json")
    stored_record = {**RECORD, "epochs": 4, "finished": False}
    assert prepare_resume(run_dir, RECORD) == stored_record
    assert refusal(lambda: prepare_resume(run_dir, {**RECORD, "kind": "prior"})) == (
        f"{run_dir}: is a 'stand-in' run, not 'prior'"
    )
    assert refusal(lambda: prepare_resume(run_dir, {**RECORD, "config": {"width": 3}})) == (
        f"{run_dir}: resume config differs from the checkpoint's (width: checkpoint 2, now 3)"
    )
    assert refusal(lambda: prepare_resume(run_dir, {**RECORD, "data_fingerprint": "g"})) == (
        f"{run_dir}: resume training data differs from the checkpoint's (data fingerprint mismatch)"
    )
    # A validation set is checked where both record one.
    write_run_record(run_dir, {**stored_record, "val_fingerprint": "a" * 20})
    assert prepare_resume(run_dir, RECORD)["val_fingerprint"] == "a" * 20  # Now: none given.
    assert refusal(
        lambda: prepare_resume(run_dir, {**RECORD, "val_fingerprint": NO_VALIDATION})
    ) == (
        f"{run_dir}: resume validation data differs from the run's (fingerprint aaaaaaaaaaaa "
        "then, no validation set now); its curve and best epoch would mix two sets: resume "
        "with the same val"
    )
    write_run_record(run_dir, stored_record)  # Written before validation was fingerprinted.
    assert prepare_resume(run_dir, {**RECORD, "val_fingerprint": "b"}) == stored_record


def test_a_run_record_must_be_this_tools(tmp_path):
    from jaxclip.train.rundir import read_run_record

    assert refusal(lambda: read_run_record(tmp_path)) == (
        f"{tmp_path}: not a run directory (no run.json)"
    )
    (tmp_path / "run.json").write_text("[1]")
    assert refusal(lambda: read_run_record(tmp_path)) == (
        f"{tmp_path / 'run.json'}: expected a JSON object, found list; not a run record of this "
        "tool"
    )
    for key, bad in (("kind", 1), ("config", "x"), ("data_fingerprint", None)):
        (tmp_path / "run.json").write_text(json.dumps({**RECORD, key: bad}))
        assert refusal(lambda: read_run_record(tmp_path)) == (
            f"{tmp_path / 'run.json'}: no valid {key!r}; not a run record of this tool"
        )
    (tmp_path / "run.json").write_text(json.dumps(RECORD))
    assert read_run_record(tmp_path) == RECORD


def test_a_checkpoint_must_name_its_run(tmp_path):
    from jaxclip.train.rundir import check_checkpoint_identity

    meta = run_identity(RECORD)
    check_checkpoint_identity(meta, RECORD, "last.npz")
    for key in ("kind", "config", "data_fingerprint"):
        other = {**meta, key: 0}
        assert refusal(lambda: check_checkpoint_identity(other, RECORD, "c.npz")) == (  # noqa: B023
            f"c.npz: this checkpoint belongs to another run ({key} differs from run.json's); it "
            "was copied or mixed in from elsewhere"
        )


def test_a_finished_run_loads_and_any_other_says_why_not(tmp_path):
    from jaxclip.train.rundir import divergence_of, load_finished_run, mark_diverged

    run = trained(tmp_path, epochs_done=4)
    assert refusal(lambda: load_finished_run(run.path, "stand-in")) == (
        f"{run.path}: the run has not finished; resume it with resume first"
    )
    assert refusal(lambda: load_finished_run(run.path, "prior")) == (
        f"{run.path}: is a 'stand-in' run, expected a 'prior' run"
    )
    run.finish()
    assert load_finished_run(run.path, "stand-in")["finished"] is True
    last = checkpoint_path(run.path)
    last.rename(run.path / "kept.npz")
    assert refusal(lambda: load_finished_run(run.path, "stand-in")) == (
        f"{run.path}: the run's checkpoint is missing"
    )
    (run.path / "kept.npz").rename(last)
    assert divergence_of(stored(run.path)) is None
    mark_diverged(run.path, 5, "val_loss", float("inf"))
    assert divergence_of(stored(run.path)) == {"epoch": 5, "metric": "val_loss", "value": "inf"}
    assert refusal(lambda: load_finished_run(run.path, "stand-in")) == (
        f"{run.path}: the run diverged at epoch 5 (its validation loss was inf), so it has no "
        f"final state; its last finite checkpoint is {last} (epoch 4)"
    )
    last.unlink()
    assert refusal(lambda: load_finished_run(run.path, "stand-in")).endswith(
        f"its last finite checkpoint is {last}"
    )
    assert divergence_of({"diverged": "text"}) is None


def test_a_resume_removes_only_the_temporaries_killed_writers_left(tmp_path):
    run = trained(tmp_path)
    torn = [run.path / ".metrics.jsonl.abc.tmp", run.path / "checkpoints" / ".last.npz.x.tmp"]
    kept = [run.path / "notes.tmp", run.path / "checkpoints" / "keep.txt"]
    for path in torn + kept:
        path.write_text("x")
    with run_in(run.path).open(lambda: state_at(0), resume=True):
        pass
    assert [p.exists() for p in torn + kept] == [False, False, True, True]


def test_a_new_run_clears_what_killed_builds_of_it_left_but_not_a_live_one(tmp_path):
    from jaxclip.runlock import lock_run_dir

    dead, live = tmp_path / ".run.new-dead", tmp_path / ".run.new-live"
    dead.mkdir()
    live.mkdir()
    (tmp_path / ".other.new-x").mkdir()  # Another run's.
    lock = lock_run_dir(live)
    try:
        with run_in(tmp_path / "run").open(lambda: state_at(0), resume=False):
            pass
    finally:
        lock.release()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.new-x", ".run.new-live", "run"]


def test_a_new_run_in_an_empty_folder_and_one_made_meanwhile(tmp_path):
    (tmp_path / "run").mkdir()
    with run_in(tmp_path / "run").open(lambda: state_at(0), resume=False):
        assert stored(tmp_path / "run")["finished"] is False
    (tmp_path / "file").write_text("x")
    assert refusal(lambda: run_in(tmp_path / "file").open(lambda: 0, resume=False).__enter__()) == (
        f"{tmp_path / 'file'}: exists and is not a directory; pass resume to continue it or "
        "choose a new out"
    )


def test_a_config_that_is_not_this_tools_is_one_line(tmp_path):
    from jaxclip.train.rundir import configs_of

    with pytest.raises(UserInputError) as refused, configs_of(tmp_path):
        raise TypeError("unexpected keyword 'width'")
    assert str(refused.value) == (
        f"{tmp_path / 'run.json'}: its config is not this tool's (unexpected keyword 'width')"
    )
    with configs_of(tmp_path):
        pass


def test_a_runs_checkpoint_loads_only_if_it_is_the_runs(tmp_path):
    from jaxclip.train.rundir import load_run_checkpoint

    trained(tmp_path)
    state = load_run_checkpoint(tmp_path / "run", RECORD, TEMPLATE)
    assert state["w"].tolist() == [2.0, 2.0]
    with pytest.raises(UserInputError, match="belongs to another run"):
        load_run_checkpoint(tmp_path / "run", {**RECORD, "kind": "x"}, TEMPLATE, "last")
    with pytest.raises(UserInputError, match="best.npz"):
        load_run_checkpoint(tmp_path / "run", RECORD, TEMPLATE, "best")


def test_a_divergence_of_an_unknown_metric_names_it_as_recorded(tmp_path):
    from jaxclip.train.rundir import diverged_message

    message = diverged_message(tmp_path, {"epoch": 2, "metric": "val_x", "value": "nan"})
    assert message.startswith(f"{tmp_path}: the run diverged at epoch 2 (its val_x was nan)")


def test_a_foreign_checkpoint_is_named_by_its_path(tmp_path):
    from jaxclip.train.rundir import load_run_checkpoint

    trained(tmp_path)
    last = checkpoint_path(tmp_path / "run")
    assert refusal(
        lambda: load_run_checkpoint(tmp_path / "run", {**RECORD, "kind": "x"}, TEMPLATE)
    ) == (
        f"{last}: this checkpoint belongs to another run (kind differs from run.json's); it was "
        "copied or mixed in from elsewhere"
    )
    save_checkpoint(last, state_at(2), {**run_identity(RECORD), "config": {}, "epoch": 2})
    assert refusal(
        lambda: run_in(tmp_path / "run").open(lambda: state_at(0), resume=True).__enter__()
    ).startswith(f"{last}: this checkpoint belongs to another run (config differs")


def test_a_resume_at_the_checkpoints_own_epochs_is_taken(tmp_path):
    trained(tmp_path, epochs_done=4)  # last at epoch 4 of 4.
    with run_in(tmp_path / "run", epochs=4).open(lambda: state_at(0), resume=True) as state:
        assert int(state["epoch"]) == 4


def test_a_checkpoint_written_before_best_was_recorded_resumes_with_none(tmp_path):
    trained(tmp_path)
    last = checkpoint_path(tmp_path / "run")
    save_checkpoint(last, state_at(2), {**run_identity(RECORD), "epoch": 2})  # No "best".
    run = run_in(tmp_path / "run", select_best="train_loss")
    with run.open(lambda: state_at(0), resume=True):
        assert run.best.meta == {}
        run.record_epoch(3, {"loss": 0.25}, state_at(3), 0.5)
    assert run.best.meta == {"value": 0.25, "epoch": 3, "metric": "train_loss"}


def test_the_best_epoch_is_the_first_of_equal_values_and_none_without_a_metric():
    from jaxclip.train.rundir import BestEpoch

    best = BestEpoch()
    best.offer("val_loss", 2, {"val_loss": 0.5}, {"w": jnp.ones(1)})
    best.offer("val_loss", 3, {"val_loss": 0.5}, {"w": jnp.zeros(1)})
    assert best.meta == {"value": 0.5, "epoch": 2, "metric": "val_loss"}
    assert float(best.pending["w"][0]) == 1.0
    unselected = BestEpoch()
    unselected.offer(None, 1, {"val_loss": 0.1}, {"w": jnp.ones(1)})
    assert unselected.meta == {} and unselected.pending is None


def test_a_run_another_process_creates_meanwhile_is_refused_and_kept(tmp_path):
    calls = []

    def init_state():
        calls.append(1)
        if len(calls) == 2:  # After the checks (the first call only traces its shapes).
            (tmp_path / "run").mkdir()
            (tmp_path / "run" / "run.json").write_text("{}")
        return state_at(0)

    assert refusal(lambda: run_in(tmp_path / "run").open(init_state, resume=False).__enter__()) == (
        f"{tmp_path / 'run'}: another process created this run meanwhile; pass resume to "
        "continue it or choose a new out"
    )
    assert stored(tmp_path / "run") == {}
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # Its staging is gone too.


def test_a_stop_at_the_first_epoch_writes_last_there(tmp_path):
    run = run_in(tmp_path / "run", epochs=4)
    with run.open(lambda: state_at(0), resume=False):
        run.record_epoch(1, {"loss": 1.0}, state_at(1), 0.5)
        run.stop(1, state_at(1), "pruned")
    state, meta = load_checkpoint(checkpoint_path(tmp_path / "run"), TEMPLATE)
    assert meta["epoch"] == 1 and float(state["w"][0]) == 1.0
    assert stored(tmp_path / "run") == {
        **RECORD,
        "epochs": 4,
        "finished": False,
        "stopped": {"epoch": 1, "why": "pruned"},
    }


def test_a_run_stopped_early_loads_as_finished_at_its_stop(tmp_path):
    from jaxclip.train.rundir import load_finished_run

    run = run_in(tmp_path / "run", epochs=4)
    with run.open(lambda: state_at(0), resume=False):
        run.record_epoch(1, {"loss": 1.0}, state_at(1), 0.5)
        run.stop(1, state_at(1), "pruned")
    assert load_finished_run(tmp_path / "run", "stand-in")["stopped"]["epoch"] == 1


def test_only_a_recorded_stop_counts_as_one():
    from jaxclip.train.rundir import stop_of

    assert stop_of({"stopped": {"epoch": 2, "why": "pruned"}}) == {"epoch": 2, "why": "pruned"}
    assert stop_of({"stopped": "yes"}) is None and stop_of({}) is None
