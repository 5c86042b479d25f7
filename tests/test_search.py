"""A search through Optuna on one machine: the study read back through Optuna's own API holds
what the run directories record; a seeded random search repeats itself; pruning stops poor
trials where their run directories say and saves epochs; the results command; bad input."""

import json
import math

import numpy as np
import optuna
import pytest

from experiments.main import main
from jaxclip.train.checkpoint import read_checkpoint
from jaxclip.train.rundir import checkpoint_path, read_metrics
from tests.test_sweep import params_of, write_spec

TINY = """
kind = "clip"
train = "train.npz"
val = "val.npz"
batch_size = 64
hidden_dim = 16
num_layers = 2
checkpoint_every = 2
"""


def search_spec(trials: int, batch: int, seed: int, checkpoint_every: int = 2) -> str:
    """A random search of ``trials`` over lr and weight decay, 3 epochs of the tiny CLIP."""
    return TINY.replace("checkpoint_every = 2", f"checkpoint_every = {checkpoint_every}") + (
        f'epochs = 3\nsampler = "random"\ntrials = {trials}\nbatch = {batch}\nseed = {seed}\n'
        "[search]\nlr = { log_uniform = [1e-4, 1e-1] }\n"
        "weight_decay = { uniform = [0.0, 0.1] }\n"
    )


SEARCH = search_spec(trials=4, batch=2, seed=3)


def run_search(data_dir, out_name: str, text: str = SEARCH, *options) -> dict:
    spec = write_spec(data_dir, text, name=f"{out_name}.toml")
    out = data_dir / out_name
    assert main(["sweep", str(spec), "--out", str(out), *options]) == 0
    return {"out": out, "rows": json.loads((out / "results.json").read_text())}


def stored_study(out):
    return optuna.load_study(study_name=out.name, storage=f"sqlite:///{out / 'study.db'}")


@pytest.fixture(scope="module")
def searched(data_dir):
    return run_search(data_dir, "searched")


def untimed(rows: list[dict]) -> list[dict]:
    return [
        {k: v for k, v in row.items() if "seconds" not in k and "per_s" not in k} for row in rows
    ]


def test_the_study_holds_every_trials_params_state_intermediate_values_and_value(searched):
    out, rows = searched["out"], searched["rows"]
    trials = stored_study(out).get_trials()
    assert sorted(t.number for t in trials) == [0, 1, 2, 3]
    by_name = {f"t{t.number:03d}": t for t in trials}
    assert sorted(by_name) == sorted(row["trial"] for row in rows)
    for row in rows:
        trial = by_name[row["trial"]]
        records = read_metrics(out / "trials" / row["trial"])
        assert trial.state == optuna.trial.TrialState.COMPLETE and row["status"] == "done"
        assert trial.params == {"lr": row["lr"], "weight_decay": row["weight_decay"]}
        assert trial.intermediate_values == {r["epoch"]: r["val_loss"] for r in records}
        assert trial.value == min(r["val_loss"] for r in records) == row["best_val_loss"]
        assert row["epochs_done"] == 3 and trial.user_attrs["status"] == "done"
        # Each trial trains with what Optuna drew for it.
        run = json.loads((out / "trials" / row["trial"] / "run.json").read_text())
        assert run["config"]["train"]["optim"]["learning_rate"] == pytest.approx(
            row["lr"], rel=1e-12
        )
    assert 1e-4 <= min(r["lr"] for r in rows) and max(r["lr"] for r in rows) <= 1e-1


def test_a_seeded_random_search_repeats_its_trials_and_results(data_dir, searched):
    again = run_search(data_dir, "searched_again")
    assert untimed(again["rows"]) == untimed(searched["rows"])
    for row in searched["rows"]:
        first = params_of(searched["out"] / "trials" / row["trial"])
        second = params_of(again["out"] / "trials" / row["trial"])
        for key in first:
            np.testing.assert_array_equal(first[key], second[key])


def test_each_search_trial_equals_its_single_run(data_dir, searched):
    row = searched["rows"][0]
    single = data_dir / "single"
    assert main(["train-clip", "--train", str(data_dir / "train.npz"), "--val",
                 str(data_dir / "val.npz"), "--out", str(single), "--epochs", "3",
                 "--batch-size", "64", "--hidden-dim", "16", "--num-layers", "2",
                 "--checkpoint-every", "2", "--seed", "3", "--lr", repr(row["lr"]),
                 "--weight-decay", repr(row["weight_decay"])]) == 0  # fmt: skip
    trial = params_of(searched["out"] / "trials" / row["trial"])
    for key, value in params_of(single).items():
        np.testing.assert_array_equal(trial[key], value)


def test_the_results_command_prints_the_ranked_table_at_any_time(searched, capsys):
    capsys.readouterr()
    assert main(["sweep-results", str(searched["out"])]) == 0
    out = capsys.readouterr().out
    assert "ranked by best_val_loss" in out
    lines = [line.split() for line in out.splitlines() if line.strip().startswith(("1 ", "2 "))]
    assert [line[1] for line in lines] == [row["trial"] for row in searched["rows"][:2]]
    assert all(line[-1] == "done" for line in lines)


def test_a_rerun_on_a_finished_study_trains_nothing_more(data_dir, searched, capsys):
    spec = data_dir / "searched.toml"
    before = {p.name: p.stat().st_mtime_ns for p in (searched["out"] / "trials").glob("*/run.json")}
    assert main(["sweep", str(spec), "--out", str(searched["out"])]) == 0
    after = {p.name: p.stat().st_mtime_ns for p in (searched["out"] / "trials").glob("*/run.json")}
    assert after == before and len(stored_study(searched["out"]).trials) == 4
    assert "search batch" not in capsys.readouterr().err


PRUNED = (
    TINY.replace("checkpoint_every = 2", "checkpoint_every = 9")
    + """epochs = 6
sampler = "random"
trials = 6
batch = 3
seed = 0
pruner = "halving"
[search]
lr = { log_uniform = [1e-4, 1e-1] }
"""
)


def test_a_pruned_trial_stops_where_its_run_directory_says_and_still_evaluates(data_dir, capsys):
    searched = run_search(data_dir, "pruned", PRUNED)
    out, rows = searched["out"], searched["rows"]
    pruned = [row for row in rows if row["status"] == "pruned"]
    assert pruned, "halving pruned no trial of six"
    study = {f"t{t.number:03d}": t for t in stored_study(out).get_trials()}
    for row in pruned:
        run_dir = out / "trials" / row["trial"]
        run = json.loads((run_dir / "run.json").read_text())
        epochs = [r["epoch"] for r in read_metrics(run_dir)]
        assert run["stopped"]["epoch"] == row["epochs_done"] == epochs[-1] < 6
        assert run["stopped"]["why"].startswith(f"pruned by halving after epoch {epochs[-1]}")
        assert study[row["trial"]].state == optuna.trial.TrialState.PRUNED
        assert sorted(study[row["trial"]].intermediate_values) == epochs
        # An ordinary run directory: its last checkpoint is at the stop, and eval-clip takes it.
        assert read_checkpoint(checkpoint_path(run_dir))[1]["epoch"] == epochs[-1]
        capsys.readouterr()
        assert main(["eval-clip", "--run", str(run_dir), "--data", str(data_dir / "val.npz")]) == 0
    assert any(row["status"] == "done" and row["epochs_done"] == 6 for row in rows)


def test_a_batch_above_max_parallel_is_refused_before_anything_is_written(data_dir, capsys):
    spec = write_spec(data_dir, SEARCH, name="toobig.toml")
    out = data_dir / "toobig"
    assert main(["sweep", str(spec), "--out", str(out), "--max-parallel", "1"]) == 2
    assert (
        capsys.readouterr()
        .err.strip()
        .endswith(
            "batch 2 is above --max-parallel 1; a batch trains together, so lower batch or raise "
            "--max-parallel"
        )
    )
    assert not out.exists()


@pytest.mark.parametrize(
    ("storage", "why"),
    [
        ("mysql://user@127.0.0.1:1/db", "ImportError: Failed to import DB access module"),
        ("postgresql+psycopg2://user@127.0.0.1:1/db", "OperationalError"),
        ("nonsense://", "NoSuchModuleError"),
    ],
)
def test_a_storage_that_cannot_be_opened_is_one_line_and_writes_nothing(
    data_dir, capsys, storage, why
):
    spec = write_spec(data_dir, SEARCH, name="nostore.toml")
    out = data_dir / "nostore"
    assert main(["sweep", str(spec), "--out", str(out), "--storage", storage]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        f"error: --storage {storage}: cannot be opened ({why}"
    )
    assert not out.exists()


def test_a_journal_in_a_missing_folder_is_one_line(data_dir, capsys):
    spec = write_spec(data_dir, SEARCH, name="nojournal.toml")
    missing = data_dir / "no" / "study.log"
    assert main(["sweep", str(spec), "--out", str(data_dir / "nojournal"), "--storage",
                 str(missing)]) == 2  # fmt: skip
    assert capsys.readouterr().err.strip() == (
        f"error: --storage {missing}: its folder does not exist"
    )


def test_another_spec_on_the_same_study_is_refused_and_writes_nothing(data_dir, capsys):
    journal = data_dir / "shared.log"
    first = run_search(data_dir, "first", SEARCH.replace("trials = 4", "trials = 2"),
                       "--storage", str(journal), "--study", "one")  # fmt: skip
    assert len(first["rows"]) == 2
    other = write_spec(data_dir, SEARCH.replace("seed = 3", "seed = 4"), name="other.toml")
    out = data_dir / "other"
    capsys.readouterr()
    code = main(
        ["sweep", str(other), "--out", str(out), "--storage", str(journal), "--study", "one"]
    )
    assert code == 2 and not out.exists()
    assert capsys.readouterr().err.strip() == (
        "error: --study one: this storage's study of that name holds another sweep (its spec "
        "or data differ); name another --study"
    )


def test_a_results_command_on_what_is_no_sweep_is_one_line(tmp_path, capsys):
    assert main(["sweep-results", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: {tmp_path}: not a sweep directory (no sweep.json and spec.toml)"
    )


def test_the_searched_values_lie_in_their_ranges(searched):
    for row in searched["rows"]:
        assert 0.0 <= row["weight_decay"] <= 0.1 and math.log10(row["lr"]) <= -1


PLANTED_EPOCHS = 8
PLANTED = TINY.replace("checkpoint_every = 2", f"checkpoint_every = {PLANTED_EPOCHS}") + (
    f"epochs = {PLANTED_EPOCHS}\n"
)
# The planted region: on these synthetic pairs the validation loss after a few epochs falls
# with the rate over the whole range, so the good trials are the few near its top; halving
# must find them without training the others.
LOW, HIGH = 1e-4, 3e-2
TOLERANCE = 0.05  # The search's best within 5 % of the grid's.


def trial_epochs(out) -> dict:
    """Epochs each trial trained, counted from its run directory's metrics."""
    return {p.name: len(read_metrics(p)) for p in sorted((out / "trials").iterdir())}


def test_halving_finds_the_grids_best_within_tolerance_on_at_most_40_percent_of_its_epochs(
    data_dir,
):
    rates = np.geomspace(LOW, HIGH, 27).tolist()
    grid = run_search(data_dir, "planted-grid", PLANTED + f"[grid]\nlr = {rates}\n")
    search = run_search(
        data_dir,
        "planted-search",
        PLANTED + 'sampler = "random"\ntrials = 27\nbatch = 9\nseed = 0\npruner = "halving"\n'
        f"[search]\nlr = {{ log_uniform = [{LOW}, {HIGH}] }}\n",
    )
    grid_epochs, search_epochs = trial_epochs(grid["out"]), trial_epochs(search["out"])
    assert len(grid_epochs) == len(search_epochs) == 27
    assert sum(grid_epochs.values()) == 27 * PLANTED_EPOCHS
    assert sum(search_epochs.values()) <= 0.4 * sum(grid_epochs.values()), search_epochs
    best_grid = min(row["best_val_loss"] for row in grid["rows"])
    best_search = min(row["best_val_loss"] for row in search["rows"])
    assert best_search <= best_grid * (1 + TOLERANCE), (best_search, best_grid)
    statuses = {row["status"] for row in search["rows"]}
    assert statuses == {"done", "pruned"}


def test_a_diverged_trial_is_told_failed_and_listed_as_diverged(data_dir):
    text = SEARCH.replace(
        "lr = { log_uniform = [1e-4, 1e-1] }", "lr = { log_uniform = [1e3, 1e4] }"
    )
    searched = run_search(data_dir, "diverging", text.replace("trials = 4", "trials = 2"))
    assert {row["status"] for row in searched["rows"]} == {"diverged"}
    for trial in stored_study(searched["out"]).get_trials():
        assert trial.state == optuna.trial.TrialState.FAIL
        assert trial.user_attrs["status"] == "diverged"
        run = json.loads(
            (searched["out"] / "trials" / f"t{trial.number:03d}" / "run.json").read_text()
        )
        assert run["diverged"]["epoch"] >= 1


def test_a_tpe_search_repeats_itself_too(data_dir):
    text = SEARCH.replace('sampler = "random"', 'sampler = "tpe"')
    first = run_search(data_dir, "tpe-first", text)
    second = run_search(data_dir, "tpe-second", text)
    assert untimed(first["rows"]) == untimed(second["rows"]) and len(first["rows"]) == 4


def test_another_spec_in_the_same_sweep_folder_is_refused(data_dir, searched, capsys):
    other = write_spec(data_dir, SEARCH.replace("seed = 3", "seed = 9"), name="other-here.toml")
    capsys.readouterr()
    assert main(["sweep", str(other), "--out", str(searched["out"])]) == 2
    assert capsys.readouterr().err.strip() == (
        f"error: {searched['out']}: holds another sweep (its spec or data differ); start a new "
        "--out"
    )
