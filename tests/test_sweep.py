"""Sweeps: each trial of a group equals the same config trained alone; resume, devices, layouts,
bad specs."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.sweep.kinds import kind_from_settings
from experiments.sweep.spec import group_trials, load_spec
from jaxclip.clip.run import train_clip_run
from jaxclip.crash_hook import CRASH_ENV
from jaxclip.train.checkpoint import META_KEY
from jaxclip.train.rundir import checkpoint_path, read_metrics
from tests.conftest import assert_clean_failure, run_python

ROOT = Path(__file__).resolve().parents[1]
TIMING = ("samples_per_s", "epoch_seconds")
CLIP_SPEC = """
kind = "clip"
train = "train.npz"
val = "val.npz"
batch_size = 64
hidden_dim = 32
num_layers = 3
checkpoint_every = 1
[grid]
lr = [1e-3, 3e-3]
[zip]
seed = [0, 1]
epochs = [3, 2]
"""


def write_spec(folder: Path, text: str, name="spec.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def clip_sweep(data_dir):
    from experiments.main import main

    spec = write_spec(data_dir, CLIP_SPEC)
    out = data_dir / "sweep"
    assert main(["sweep", str(spec), "--out", str(out)]) == 0
    return {"spec": spec, "out": out, "trials": load_spec(spec)["trials"]}


def params_of(run_dir) -> dict:
    with np.load(checkpoint_path(run_dir)) as checkpoint:
        return {k: checkpoint[k] for k in checkpoint.files if k != META_KEY}


# A bias followed by a LayerNorm (the prior's input and hidden layers) has a gradient of 0
# up to rounding: Adam turns that noise into +-lr steps, so such a leaf matches only loosely on
# any two machines or batchings (about 1e-4 of the tree here), so it is left out.
GRADIENT_FREE = ("['input']['bias']", "['hidden']['bias']")


def assert_close_params(ours: dict, theirs: dict, rtol=1e-5, leaf_rtol=None):
    """Parameters and BatchNorm statistics within ``rtol`` (relative norm) over the whole
    tree, and within ``leaf_rtol`` (default ``rtol``) leaf by leaf. The optimizer's moments
    are not compared."""
    leaf_rtol = leaf_rtol or rtol
    keys = [
        k
        for k in theirs
        if k.startswith(("['params']", "['model_state']")) and not k.endswith(GRADIENT_FREE)
    ]
    assert ours.keys() == theirs.keys() and keys
    floats = [k for k in keys if theirs[k].dtype.kind == "f"]
    total = sum(float(np.sum((ours[k] - theirs[k]) ** 2)) for k in floats)
    assert np.sqrt(total / sum(float(np.sum(theirs[k] ** 2)) for k in floats)) <= rtol
    for key in keys:
        if theirs[key].dtype.kind == "f" and theirs[key].size > 1:
            scale = max(np.linalg.norm(theirs[key]), 1e-30)
            error = np.linalg.norm(ours[key] - theirs[key]) / scale
            assert error <= leaf_rtol, (key, error)
        else:
            np.testing.assert_allclose(ours[key], theirs[key], rtol=leaf_rtol, err_msg=key)


def assert_bitwise_run(ours: Path, theirs: Path):
    """Every array of the final checkpoints (parameters, BatchNorm state, optimizer state,
    key, epoch) bitwise equal, and every metric but the timings exactly equal."""
    mine, other = params_of(ours), params_of(theirs)
    assert mine.keys() == other.keys() and mine
    for key in other:
        np.testing.assert_array_equal(mine[key], other[key], err_msg=key)
    assert strip(read_metrics(ours)) == strip(read_metrics(theirs))


def strip(records):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in records]


def assert_same_metrics(ours, theirs):
    assert [r["epoch"] for r in ours] == [r["epoch"] for r in theirs]
    for mine, single in zip(strip(ours), strip(theirs), strict=True):
        assert mine.keys() == single.keys()
        for key in single:
            assert mine[key] == pytest.approx(single[key], rel=1e-4, abs=1e-6), key


@pytest.mark.parametrize(
    "kind, axis",
    [
        ("clip", "batch_size = [32, 64]"),
        ("clip", "hidden_dim = [32, 48]"),
        ("clip", "num_layers = [3, 4]"),
        ("clip", "b1 = [0.9, 0.8]"),
        ("clip", "b2 = [0.999, 0.99]"),
        ("prior", "batch_size = [32, 64]"),
        ("prior", "hidden_dim = [32, 48]"),
        ("prior", "latent_dim = [4, 8]"),
        ("prior", 'kl_reduction = ["sum", "mean"]'),
    ],
)
def test_trials_that_differ_in_shapes_or_constants_train_in_groups_of_their_own(
    data_dir, kind, axis
):
    text = f'kind = "{kind}"\ntrain = "train.npz"\n[grid]\n{axis}\nlr = [1e-3, 2e-3]'
    spec = load_spec(write_spec(data_dir, text, name="groups.toml"))
    # The grid's order: the first axis outermost, so t000 and t001 share its first value.
    assert group_trials(spec) == [["t000", "t001"], ["t002", "t003"]]


def test_sweep_json_holds_the_spec_not_one_entry_per_trial(clip_sweep):
    record = json.loads((clip_sweep["out"] / "sweep.json").read_text())
    assert "trials" not in record["spec"] and len(clip_sweep["trials"]) == 4
    # The axes, which make the trials again, as CLIP_SPEC writes them.
    assert record["spec"]["axis_values"] == {
        "lr": ["grid", [1e-3, 3e-3]],
        "seed": ["zip", [0, 1]],
        "epochs": ["zip", [3, 2]],
    }


def test_a_trial_with_fewer_epochs_stops_and_outputs_are_written(clip_sweep):
    out = clip_sweep["out"]
    short = [n for n, s in clip_sweep["trials"].items() if s["epochs"] == 2]
    for name in short:
        assert [r["epoch"] for r in read_metrics(out / "trials" / name)] == [1, 2]
    rows = json.loads((out / "results.json").read_text())
    assert {r["trial"] for r in rows} == set(clip_sweep["trials"])
    assert {"trial", "lr", "seed", "epochs", "best_val_loss", "final_val_loss"} <= set(rows[0])
    assert rows == sorted(rows, key=lambda r: r["best_val_loss"])
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["trial", "lr", "seed", "epochs"]
    assert (out / "sweep.png").read_bytes()[:4] == b"\x89PNG"


def test_results_rows_are_what_each_trials_metrics_say(clip_sweep):
    """Each row worked out from its trial's own metrics.jsonl; the epochs by hand from
    CLIP_SPEC: lr is the grid, (seed, epochs) = (0, 3) and (1, 2) the zip."""
    epochs = {"t000": 3, "t001": 2, "t002": 3, "t003": 2}
    rows = {r["trial"]: r for r in json.loads((clip_sweep["out"] / "results.json").read_text())}
    assert rows.keys() == epochs.keys()
    for name, row in rows.items():
        records = read_metrics(clip_sweep["out"] / "trials" / name)
        assert len(records) == epochs[name] == row["epochs_done"] == row["epochs"]
        assert row["status"] == "done"  # Each trial against its own epochs.
        losses = [r["val_loss"] for r in records]
        assert row["final_val_loss"] == losses[-1] and row["best_val_loss"] == min(losses)
        recalls = [r["val_a2v_r10"] for r in records]
        assert row["final_val_a2v_r10"] == recalls[-1]
        assert row["best_val_a2v_r10"] == max(recalls)
        assert row["final_train_loss"] == records[-1]["train_loss"]
        assert losses[-1] != losses[0]  # So a first-epoch "final" would show.


def test_trials_work_with_the_run_commands(cli, clip_sweep, data_dir, tmp_path):
    trial = clip_sweep["out"] / "trials" / "t000"
    assert cli("eval-clip", "--run", trial, "--data", data_dir / "val.npz").code == 0
    out = tmp_path / "p.npz"
    assert (
        cli("prior-data", "--clip", trial, "--data", data_dir / "val.npz", "--out", out).code == 0
    )


def sweep_process(spec, out, *extra, env_extra=None):
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", **(env_extra or {})}
    return subprocess.run(
        [sys.executable, "-m", "experiments.main", "sweep", str(spec), "--out", str(out), *extra],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


# Split into two CPU devices, as the sweep command splits a two-core host by default. With
# --max-parallel 3 the first group's chunk (3 trials) spreads over both devices with one
# never-active padding lane, and the last trial trains on one device.
TWO_DEVICES = ("--cpu-devices", "2", "--max-parallel", "3")


@pytest.fixture(scope="module")
def two_device_sweep(clip_sweep, tmp_path_factory):
    out = tmp_path_factory.mktemp("two_devices") / "sweep"
    result = sweep_process(clip_sweep["spec"], out, *TWO_DEVICES)
    assert result.returncode == 0, result.stderr
    assert "3 trials (side by side on 2 cpu devices)" in result.stderr
    assert "1 trial (side by side on 1 cpu device)" in result.stderr
    return out


def test_a_killed_sweep_resumes_bitwise(clip_sweep, two_device_sweep, tmp_path):
    out = tmp_path / "killed"
    # Killed right after the first trial's epoch-2 checkpoint: the others are at epoch 1.
    crash = {CRASH_ENV: "checkpoint-renamed:2"}
    killed = sweep_process(clip_sweep["spec"], out, *TWO_DEVICES, env_extra=crash)
    assert killed.returncode == -9, killed.stderr
    resumed = sweep_process(clip_sweep["spec"], out, *TWO_DEVICES, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    for name in clip_sweep["trials"]:
        ours = params_of(out / "trials" / name)
        whole = params_of(two_device_sweep / "trials" / name)
        for key in whole:
            np.testing.assert_array_equal(ours[key], whole[key], err_msg=f"{name} {key}")
        assert strip(read_metrics(out / "trials" / name)) == strip(
            read_metrics(two_device_sweep / "trials" / name)
        )


def test_the_trial_axis_shards_over_two_devices(clip_sweep, two_device_sweep):
    # Side by side on each device, a trial runs its single run's program, but XLA compiles the
    # program sharded over two devices apart, and its products round differently: the trial
    # matches the one-device sweep (and so its single run) within 1e-5, not bitwise.
    for name in clip_sweep["trials"]:
        ours, one_device = two_device_sweep / "trials" / name, clip_sweep["out"] / "trials" / name
        assert_close_params(params_of(ours), params_of(one_device))
        assert_same_metrics(read_metrics(ours), read_metrics(one_device))


def test_both_layouts_split_the_trial_axis_over_two_devices():
    # Over two CPU devices (a subprocess of its own), each device trains half of the trials:
    # vmapped (the layout of accelerators) through XLA's partitioner, side by side through
    # shard_map with no batched product. Both match one device's side-by-side group.
    code = "import json; from tests.sweep_groups import report_layouts_over_two_devices as r; "
    two = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    report, _ = run_python(code + "print(json.dumps(r()))", env_extra=two)
    for layout in ("vmapped", "side by side"):
        assert report[layout]["error"] <= 1e-5, report
        assert report[layout]["shard_trials"] == [2] and report[layout]["devices"] == 2, report
    assert report["vmapped"]["batched_dot"] and not report["side by side"]["batched_dot"]


def test_a_group_uses_at_most_one_device_per_trial():
    import jax

    from jaxclip.train.trials import group_devices

    devices = [jax.devices()[0]] * 4  # Stand-ins: only their count matters.
    assert len(group_devices(devices, 3)) == 3
    assert len(group_devices(devices, 9)) == 4
    assert len(group_devices(devices, 1)) == 1


CLIP_HEAD = 'kind = "clip"\ntrain = "train.npz"\n'  # What every spec below starts with.
BAD_SPECS = {
    "unknown key": (
        CLIP_HEAD + "learning_rate = 1\n[grid]\nlr = [1e-3]",
        "unknown key 'learning_rate'",
    ),
    "not sweepable": (
        CLIP_HEAD + '[grid]\nrecipe = ["default"]',
        "recipe is not sweepable",
    ),
    "empty grid": (CLIP_HEAD, "the grid is empty"),
    "empty axis": (CLIP_HEAD + "[grid]\nlr = []", "non-empty list"),
    "wrong type": (CLIP_HEAD + "[grid]\nseed = [0.5]", "seed must be int"),
    "grid and zip": (
        CLIP_HEAD + "[grid]\nlr = [1e-3]\n[zip]\nlr = [1e-3]",
        "in both [grid] and [zip]",
    ),
    "base and axis": (
        CLIP_HEAD + "lr = 1e-2\n[grid]\nlr = [1e-3, 2e-3]",
        "lr is both a base setting (lr = 0.01) and an axis of [grid]; keep one",
    ),
    "zip lengths": (
        CLIP_HEAD + "[zip]\nlr = [1e-3, 2e-3]\nseed = [0]",
        "different lengths",
    ),
    "bad data": ('kind = "clip"\ntrain = "missing.npz"\n[grid]\nlr = [1e-3]', "file not found"),
    "bad kind": ('kind = "text"\ntrain = "train.npz"\n[grid]\nlr = [1e-3]', "kind must be"),
    "not toml": ("kind = = clip", "not valid TOML"),
    "repeated trial": (
        CLIP_HEAD + "[grid]\nlr = [1e-3, 0.001]\nseed = [0]",
        "trials t000 and t001 have the same settings (lr 0.001, seed 0)",
    ),
    "too many trials": (
        CLIP_HEAD
        + "[grid]\n"
        + "\n".join(f"{axis} = {list(range(1, 101))}" for axis in ("seed", "epochs", "num_layers")),
        "the spec makes 1,000,000 trials, more than the limit of 10,000",
    ),
    "seed out of range": (
        CLIP_HEAD + "[grid]\nseed = [0, 18446744073709551616]",
        "[grid] seed must be an integer seed in [0, 9223372036854775807], got 18446744073709551616",
    ),
    "negative seed": (
        CLIP_HEAD + "seed = -1\n[grid]\nlr = [1e-3]",
        "seed must be an integer seed in [0, 9223372036854775807], got -1",
    ),
    "other kind's setting": (
        CLIP_HEAD + "[grid]\nbeta = [1.0]",
        "beta is not sweepable (not a clip setting)",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_SPECS))
def test_bad_specs_are_refused_before_anything_is_written(cli, data_dir, tmp_path, case):
    text, fragment = BAD_SPECS[case]
    spec = write_spec(data_dir, text, name=f"bad_{case.replace(' ', '_')}.toml")
    result = cli("sweep", spec, "--out", tmp_path / "out")
    assert_clean_failure(result, fragment)
    assert not (tmp_path / "out").exists()


def test_max_trials_sets_the_limit(cli, data_dir, tmp_path):
    text = 'kind = "clip"\ntrain = "train.npz"\n[grid]\nlr = [1e-3, 2e-3, 3e-3]'
    spec = write_spec(data_dir, text, name="three.toml")
    result = cli("sweep", spec, "--out", tmp_path / "out", "--max-trials", "2")
    assert_clean_failure(result, "makes 3 trials, more than the limit of 2", "--max-trials")
    assert not (tmp_path / "out").exists()


def test_a_zip_axis_may_repeat_a_value_that_its_partner_tells_apart(data_dir):
    text = 'kind = "clip"\ntrain = "train.npz"\n[zip]\nlr = [1e-3, 1e-3]\nseed = [0, 1]'
    trials = load_spec(write_spec(data_dir, text, name="zip_repeat.toml"))["trials"]
    assert [(t["lr"], t["seed"]) for t in trials.values()] == [(1e-3, 0), (1e-3, 1)]


def test_resume_with_a_changed_spec_is_refused(cli, clip_sweep, data_dir, tmp_path):
    changed = write_spec(data_dir, CLIP_SPEC.replace("3e-3", "2e-3"), name="changed.toml")
    result = cli("sweep", changed, "--out", clip_sweep["out"], "--resume")
    assert_clean_failure(result, "changed spec")


def test_a_bf16_sweep_trains_its_trials_in_bf16(cli, data_dir, tmp_path):
    from jaxclip.data.pairs import load_pairs

    spec = write_spec(tmp_path, CLIP_SPEC.replace('"train.npz"', f'"{data_dir}/train.npz"'))
    spec.write_text(spec.read_text().replace('"val.npz"', f'"{data_dir}/val.npz"'))
    out = tmp_path / "sweep"
    result = cli("sweep", spec, "--out", out, "--precision", "bf16")
    assert result.code == 0, result.err
    name, settings = "t000", load_spec(spec)["trials"]["t000"]
    record = json.loads((out / "trials" / name / "run.json").read_text())
    assert record["config"]["train"]["precision"] == "bf16"
    kind = kind_from_settings("clip", {**settings, "precision": "bf16"})
    config, train_config = kind.config, kind.train_config
    alone = tmp_path / "alone"
    train_clip_run(
        alone,
        config,
        train_config,
        load_pairs(data_dir / "train.npz", audio_dim=527),
        load_pairs(data_dir / "val.npz", audio_dim=527),
        epochs=settings["epochs"],
        checkpoint_every=1,
        resume=False,
    )
    assert json.loads((alone / "run.json").read_text()) == record
    # Side by side, the trial's bf16 products are its single run's: as close as in float32.
    assert_bitwise_run(out / "trials" / name, alone)
    result = cli("sweep", spec, "--out", out, "--resume")  # float32 now: a changed spec.
    assert_clean_failure(result, "changed spec")


def _group_program_text(side_by_side: bool) -> str:
    import jax

    from tests.sweep_groups import compiled_group

    return compiled_group(side_by_side, jax.devices()[:1])[0].as_text()


def test_a_group_side_by_side_runs_single_products_and_vmapped_batched_ones():
    # On one CPU device a sweep runs side by side: every product of the compiled group is the
    # single run's unbatched dot; vmapped, the products carry the trial axis as a batch axis.
    from tests.sweep_groups import BATCHED_DOT as batched_dot

    dots = re.compile(r" dot\(")
    side_by_side, vmapped = _group_program_text(True), _group_program_text(False)
    assert len(dots.findall(side_by_side)) > 0 and not batched_dot.search(side_by_side)
    assert batched_dot.search(vmapped)


def test_trials_in_turn_train_bitwise_their_single_runs(cli, data_dir, tmp_path, monkeypatch):
    """A group whose trials' steps each fill the CPU trains them one after another on one
    compiled epoch: each trial, the 2-epoch one too, is its single run bit for bit."""
    from jaxclip.data.pairs import load_pairs
    from jaxclip.train import cpu_layout

    monkeypatch.setattr(cpu_layout, "IN_TURN_FLOPS", 1)  # These small trials' steps count as full.
    spec = write_spec(tmp_path, CLIP_SPEC.replace('"train.npz"', f'"{data_dir}/train.npz"'))
    spec.write_text(spec.read_text().replace('"val.npz"', f'"{data_dir}/val.npz"'))
    out = tmp_path / "sweep"
    result = cli("sweep", spec, "--out", out)
    assert result.code == 0, result.err
    assert "compiled one epoch of 4 trials (in turn on 1 cpu device)" in result.err
    data = [load_pairs(data_dir / f"{name}.npz", audio_dim=527) for name in ("train", "val")]
    for name, settings in load_spec(spec)["trials"].items():
        alone = tmp_path / f"alone_{name}"
        kind = kind_from_settings("clip", settings)
        train_clip_run(alone, kind.config, kind.train_config, *data,
                       epochs=settings["epochs"],
                       checkpoint_every=1, resume=False)  # fmt: skip
        assert_bitwise_run(out / "trials" / name, alone)
        expected = list(range(1, settings["epochs"] + 1))
        assert [r["epoch"] for r in read_metrics(out / "trials" / name)] == expected
