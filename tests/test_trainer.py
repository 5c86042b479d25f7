"""The one host loop (``jaxclip.train.trainer.train_lanes``) driven by a stand-in runner over
real run directories in a temporary folder: which lanes advance, what each run directory
holds after, the transfer guard, divergence for a run and for a trial, the compile line."""

import contextlib
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxclip.errors import TrainingDivergedError
from jaxclip.train.checkpoint import load_checkpoint
from jaxclip.train.rundir import FitSpec, RunDir, checkpoint_path, read_metrics, run_identity
from jaxclip.train.trainer import Lane, Processes, this_process, train_lanes

RECORD = {"kind": "stand-in", "config": {"width": 2}, "data_fingerprint": "f", "finished": False}


def initial_state() -> dict:
    return {"key": jax.random.key_data(jax.random.key(0)), "epoch": jnp.int32(0), "w": jnp.zeros(2)}


class StandInRunner:
    """Each lane's "epoch" adds one to its weights; its loss is the scripted ``losses[lane]``
    at that epoch (one per step), so the test knows every number the loop sees."""

    compiled_what = "the stand-in epoch"

    def __init__(self, states, losses, transfers="disallow", implicit_copy=False):
        self.states, self.losses = list(states), losses
        self.transfers, self.implicit_copy = transfers, implicit_copy
        self.compiled = 0
        self.advanced = []  # (epoch, active) of every call.
        self.retired = []  # (lane, after epoch) of every retirement.

    def compile(self):
        self.compiled += 1
        self.step = jax.jit(lambda s: {**s, "w": s["w"] + 1, "epoch": s["epoch"] + 1})
        self.step(initial_state())  # Compiled now, outside the epoch's guard.

    def retire(self, lane):
        self.retired.append((lane, len(self.advanced)))

    def advance(self, epoch, active):
        self.advanced.append((epoch, list(active)))
        metrics = [None] * len(self.states)
        for lane, state in enumerate(self.states):
            if not active[lane]:
                continue
            if self.implicit_copy:
                jnp.add(state["w"], np.ones(2, np.float32))  # A hidden host->device copy.
            self.states[lane] = self.step(state)
            metrics[lane] = {"loss": np.asarray(self.losses[lane][epoch - 1], np.float32)}
        return metrics, self.states


def open_lanes(stack, tmp_path, epochs, checkpoint_every=1, **spec_fields):
    lanes, states = [], []
    for index, count in enumerate(epochs):
        run_dir = tmp_path / f"t{index}"
        spec = FitSpec(run_dir, count, checkpoint_every, 8, 1e-3, identity=run_identity(RECORD),
                       **spec_fields)  # fmt: skip
        run = RunDir(spec, RECORD)
        state = stack.enter_context(run.open(initial_state, resume=False))
        lanes.append(Lane(f"t{index}", run, int(state["epoch"])))
        states.append(state)
    return lanes, states


def stored(run_dir) -> dict:
    return json.loads((run_dir / "run.json").read_text())


def test_each_lane_advances_to_its_own_epochs_and_is_finished_there(tmp_path, capsys):
    ends = []
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [3, 1])
        runner = StandInRunner(states, [[3.0, 2.0, 1.0], [5.0]])
        train_lanes(runner, lanes, label="group", trials=True, on_epoch_end=ends.append)
    assert runner.compiled == 1 and ends == [1, 2, 3]
    assert runner.advanced == [(1, [True, True]), (2, [True, False]), (3, [True, False])]
    assert runner.retired == [(1, 1), (0, 3)]
    assert [r["train_loss"] for r in read_metrics(tmp_path / "t0")] == [3.0, 2.0, 1.0]
    assert [r["train_loss"] for r in read_metrics(tmp_path / "t1")] == [5.0]
    assert [stored(tmp_path / n)["finished"] for n in ("t0", "t1")] == [True, True]
    assert "group: compiled the stand-in epoch in" in capsys.readouterr().err


def test_a_lane_checkpointed_at_its_epochs_is_finished_without_training(tmp_path):
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [2])
        lanes[0].done = 2  # As a resume whose last checkpoint is the run's last epoch.
        runner = StandInRunner(states, [[1.0, 1.0]])
        train_lanes(runner, lanes, label="run")
    assert runner.advanced == [] and stored(tmp_path / "t0")["finished"] is True
    assert runner.retired == [(0, 0)]


def test_a_lane_behind_the_others_catches_up_first(tmp_path):
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [3, 3])
        lanes[1].done = 2
        runner = StandInRunner(states, [[1.0] * 3, [1.0] * 3])
        train_lanes(runner, lanes, label="group", trials=True)
    assert runner.advanced == [(1, [True, False]), (2, [True, False]), (3, [True, True])]


@pytest.mark.parametrize("loss", [math.nan, math.inf])
def test_a_diverged_trial_drops_out_and_the_others_go_on(tmp_path, capsys, loss):
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [3, 3])
        runner = StandInRunner(states, [[1.0, loss, 1.0], [2.0, 2.0, 2.0]])
        train_lanes(runner, lanes, label="group", trials=True)
    assert runner.advanced[-1] == (3, [False, True])
    assert runner.retired == [(0, 2), (1, 3)]
    assert len(read_metrics(tmp_path / "t0")) == 1 and len(read_metrics(tmp_path / "t1")) == 3
    assert stored(tmp_path / "t0")["diverged"] == {
        "epoch": 2,
        "metric": "train_loss",
        "value": str(loss),
    }
    assert "finished" in stored(tmp_path / "t1") and stored(tmp_path / "t1")["finished"]
    assert stored(tmp_path / "t0")["finished"] is False
    err = capsys.readouterr().err
    assert f"warning: t0: training loss is {loss} at epoch 2; the trial stops" in err


def test_a_diverged_run_stops_naming_its_last_good_checkpoint(tmp_path):
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [4], checkpoint_every=2)
        runner = StandInRunner(states, [[1.0, 1.0, math.nan, 1.0]])
        with pytest.raises(TrainingDivergedError) as stop:
            train_lanes(runner, lanes, label="run")
    assert str(stop.value) == (
        f"epoch 3: training loss is nan; stopped, the last good checkpoint "
        f"{checkpoint_path(tmp_path / 't0')} (epoch 2) is kept"
    )
    assert len(runner.advanced) == 3


@pytest.mark.parametrize("transfers, refused", [("disallow", True), ("allow", False)])
def test_each_epoch_runs_under_the_runners_transfer_guard(tmp_path, transfers, refused):
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [1])
        runner = StandInRunner(states, [[1.0]], transfers=transfers, implicit_copy=True)
        guard = pytest.raises(Exception, match="Disallowed host-to-device")
        with guard if refused else contextlib.nullcontext():
            train_lanes(runner, lanes, label="run")
    assert stored(tmp_path / "t0")["finished"] is not refused


def test_the_bar_shows_a_runs_metrics_and_a_groups_best_trial(tmp_path, capsys):
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [1, 1])
        train_lanes(StandInRunner(states, [[0.25], [0.5]]), lanes, label="group", trials=True)
    assert "best=t0 0.2500" in capsys.readouterr().err


def ticking(*times):
    """A clock that reads ``times`` in turn."""
    readings = iter(times)
    return lambda: next(readings)


def test_the_loop_times_the_compile_and_each_epoch_by_its_clock(tmp_path, capsys):
    clock = ticking(10.0, 12.5, 20.0, 20.5, 30.0, 30.25)  # Compile 2.5 s; epochs 0.5, 0.25 s.
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [2], select_best="train_loss")
        train_lanes(StandInRunner(states, [[2.0, 1.0]]), lanes, label="run", clock=clock)
    lines = read_metrics(tmp_path / "t0")
    assert [(r["epoch_seconds"], r["samples_per_s"]) for r in lines] == [(0.5, 16.0), (0.25, 32.0)]
    err = capsys.readouterr().err
    assert "run: compiled the stand-in epoch in 2.5 s" in err
    bar = [line for line in err.splitlines() if line.startswith("run: 2/2 epoch")]
    assert bar and bar[-1].endswith("loss=1.0000, samples/s=32, train_loss=1.0000")


def test_each_lane_writes_its_own_state_to_its_checkpoints(tmp_path):
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [3, 1], select_best="train_loss")
        train_lanes(StandInRunner(states, [[3.0, 1.0, 2.0], [1.0]]), lanes, label="g", trials=True)
    template = jax.eval_shape(initial_state)
    for name, last, best in (("t0", 3, 2), ("t1", 1, 1)):
        state, _ = load_checkpoint(checkpoint_path(tmp_path / name), template)
        kept, meta = load_checkpoint(checkpoint_path(tmp_path / name, "best"), template)
        assert state["w"].tolist() == [last, last] and kept["w"].tolist() == [best, best]
        assert meta["epoch"] == best


def test_a_group_ranks_its_trials_by_validation_loss_where_there_is_one(tmp_path, capsys):
    scores = iter([0.5, 0.1])  # t0's validation loss, then t1's.
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(
            stack, tmp_path, [1, 1], evaluate=lambda state: {"val_loss": next(scores)}
        )
        train_lanes(StandInRunner(states, [[0.2], [0.3]]), lanes, label="g", trials=True)
    assert "best=t1 0.1000" in capsys.readouterr().err  # Not t0, whose training loss is lower.


def test_a_process_other_than_process_0_books_nothing_and_stops_when_told(tmp_path, capsys):
    heard = []

    def told(word, fallback):
        heard.append((word, fallback))
        return None if len(heard) < 2 else fallback  # Process 0 says stop at epoch 2.

    other = Processes(main=False, several=True, told=told)
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [3], evaluate=lambda state: {"val_loss": 1})
        with pytest.raises(TrainingDivergedError, match="^epoch 2: validation diverged; stopped"):
            train_lanes(StandInRunner(states, [[1.0] * 3]), lanes, label="run", processes=other)
    assert heard == [(None, "epoch 1: validation diverged"), (None, "epoch 2: validation diverged")]
    assert read_metrics(tmp_path / "t0") == [] and stored(tmp_path / "t0")["finished"] is False
    assert capsys.readouterr().err == ""  # No compile line, no bar.


def test_a_process_other_than_process_0_finishes_no_run(tmp_path, capsys):
    other = Processes(main=False, several=True, told=lambda word, fallback: word)
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [2])
        lanes[0].done = 2
        train_lanes(StandInRunner(states, [[1.0] * 2]), lanes, label="run", processes=other)
    assert stored(tmp_path / "t0")["finished"] is False and capsys.readouterr().err == ""


def test_one_process_asks_no_other_and_books_its_own_device_state(tmp_path):
    asked, seen = [], []
    alone = Processes(main=True, several=False, told=lambda word, fallback: asked.append(word))
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(
            stack, tmp_path, [1], evaluate=lambda state: seen.append(state["w"]) or {"val_loss": 1}
        )
        train_lanes(StandInRunner(states, [[1.0]]), lanes, label="run", processes=alone)
    assert asked == [] and isinstance(seen[0], jax.Array)


def test_a_process_other_than_process_0_stops_at_its_own_infinite_loss(tmp_path):
    other = Processes(main=False, several=True, told=lambda word, fallback: word)
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [3], evaluate=lambda state: {"val_loss": 1})
        with pytest.raises(TrainingDivergedError, match="^epoch 2: training loss is inf; stopped"):
            runner = StandInRunner(states, [[1.0, math.inf, 1.0]])
            train_lanes(runner, lanes, label="run", processes=other)
    assert stored(tmp_path / "t0")["finished"] is False  # Its lane is not finished there.


def test_process_0_of_several_books_its_own_replica(tmp_path):
    main = Processes(main=True, several=True, told=lambda word, fallback: word)
    seen = []
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(
            stack,
            tmp_path,
            [2],
            select_best="train_loss",
            describe=lambda state: seen.append(state["w"]) or {},
        )
        train_lanes(StandInRunner(states, [[1.0, 2.0]]), lanes, label="run", processes=main)
    state, _ = load_checkpoint(checkpoint_path(tmp_path / "t0"), jax.eval_shape(initial_state))
    assert state["w"].tolist() == [2.0, 2.0] and stored(tmp_path / "t0")["finished"] is True
    assert all(isinstance(w, np.ndarray) for w in seen)  # Host copies of its replica.


def test_a_group_whose_every_trial_diverged_names_no_best(tmp_path, capsys):
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [1, 1])
        runner = StandInRunner(states, [[math.nan], [math.inf]])
        train_lanes(runner, lanes, label="group", trials=True)
    assert "best=" not in capsys.readouterr().err


def test_a_runs_bar_shows_its_retrieval_score(tmp_path, capsys):
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [1], evaluate=lambda s: {"val_a2v_r1": 0.5})
        train_lanes(StandInRunner(states, [[1.0]]), lanes, label="run")
    assert capsys.readouterr().err.rstrip().endswith("val_a2v_r1=0.5000")


def test_this_process_is_the_only_one_here():
    assert this_process() == Processes(main=True, several=False)


def test_the_loop_is_written_once():
    """The transfer guard is the loop's alone, and no runner is told apart by its attributes."""
    from tests.import_rules import ROOT

    sources = {p.name: p.read_text() for p in (ROOT / "jaxclip" / "train").glob("*.py")}
    assert [name for name, text in sources.items() if "transfer_guard(" in text] == ["trainer.py"]
    assert [name for name, text in sources.items() if "hasattr(" in text] == []
    assert [name for name, text in sources.items() if "def partial_batch(" in text] == ["epoch.py"]


def test_the_bar_of_a_resumed_run_counts_from_its_checkpoint(tmp_path, capsys):
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [3])
        lanes[0].done = 1
        train_lanes(StandInRunner(states, [[1.0] * 3]), lanes, label="run")
    bars = [line for line in capsys.readouterr().err.splitlines() if line.startswith("run: ")]
    assert [line.split(",")[0] for line in bars[1:]] == ["run: 2/3 epoch", "run: 3/3 epoch"]


def test_a_judged_lane_stops_where_its_judge_says_and_records_why(tmp_path, capsys):
    asked = []

    def judge(name, epoch, line):
        asked.append((name, epoch, line["train_loss"]))
        return "val_loss 2 is worse than the median" if (name, epoch) == ("t1", 2) else None

    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [4, 4], checkpoint_every=3)
        runner = StandInRunner(states, [[1.0] * 4, [2.0] * 4])
        train_lanes(runner, lanes, label="group", trials=True, judge=judge)
    # Asked after every good epoch short of a lane's last; never again after a stop.
    assert asked == [("t0", 1, 1.0), ("t1", 1, 2.0), ("t0", 2, 1.0), ("t1", 2, 2.0), ("t0", 3, 1.0)]
    assert runner.advanced[2:] == [(3, [True, False]), (4, [True, False])]
    assert runner.retired == [(1, 2), (0, 4)]
    record = stored(tmp_path / "t1")
    assert record["stopped"] == {"epoch": 2, "why": "val_loss 2 is worse than the median"}
    assert record["finished"] is False and stored(tmp_path / "t0")["finished"] is True
    assert [r["epoch"] for r in read_metrics(tmp_path / "t1")] == [1, 2]
    # Its last checkpoint is the stop's epoch (not the last checkpoint_every epoch, 0): it
    # loads as any run's.
    state, meta = load_checkpoint(checkpoint_path(tmp_path / "t1"), initial_state())
    assert meta["epoch"] == 2 and float(state["w"][0]) == 2.0 and int(state["epoch"]) == 2
    assert (
        "t1: stopped after epoch 2: val_loss 2 is worse than the median" in capsys.readouterr().err
    )


def test_a_stop_at_a_checkpoint_epoch_keeps_that_checkpoint(tmp_path):
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [4], checkpoint_every=2)
        runner = StandInRunner(states, [[1.0] * 4])
        train_lanes(
            runner, lanes, label="run", judge=lambda n, e, line: "enough" if e == 2 else None
        )
    assert stored(tmp_path / "t0")["stopped"] == {"epoch": 2, "why": "enough"}
    assert load_checkpoint(checkpoint_path(tmp_path / "t0"), initial_state())[1]["epoch"] == 2


def test_only_process_0_judges_and_every_process_hears_its_verdict(tmp_path, capsys):
    heard, judged = [], []

    def told(word, fallback):
        heard.append((word, fallback))
        return fallback if len(heard) == 2 else None  # Process 0 stops the lane at epoch 2.

    def judge(name, epoch, line):
        judged.append(epoch)
        return "pruned"

    other = Processes(main=False, several=True, told=told)
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [4])
        runner = StandInRunner(states, [[1.0] * 4])
        train_lanes(runner, lanes, label="run", judge=judge, processes=other)
    assert judged == [] and heard == [
        (None, "epoch 1: stopped early"),
        (None, "epoch 2: stopped early"),
    ]
    assert lanes[0].stopped and len(runner.advanced) == 2
    assert "stopped" not in stored(tmp_path / "t0")  # Only process 0 writes the run.
    assert "t0: stopped after epoch 2: epoch 2: stopped early" in capsys.readouterr().err


def test_process_0_of_several_tells_the_others_its_own_verdict(tmp_path):
    heard = []
    main = Processes(
        main=True, several=True, told=lambda word, fallback: heard.append(word) or word
    )
    with contextlib.ExitStack() as stack:
        lanes, states = open_lanes(stack, tmp_path, [3])
        train_lanes(StandInRunner(states, [[1.0] * 3]), lanes, label="run", processes=main,
                    judge=lambda name, epoch, line: "enough" if epoch == 2 else None)  # fmt: skip
    assert heard == [None, "enough"]
    assert stored(tmp_path / "t0")["stopped"] == {"epoch": 2, "why": "enough"}
