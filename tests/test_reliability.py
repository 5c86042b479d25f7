"""Hostile but fair inputs through the real entry point: no silent wrong result, no traceback,
one writer per run, crash-consistent run directories."""

import json
import os
import shutil
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
import soundfile
import torch

from jaxclip.crash_hook import CRASH_ENV
from jaxclip.data.pairs import load_arrays
from jaxclip.fileio import save_npz_atomic
from jaxclip.nn.retrieval import retrieval_ranks
from jaxclip.runlock import lock_run_dir
from jaxclip.train.checkpoint import META_KEY
from jaxclip.train.rundir import checkpoint_path, read_metrics
from tests.conftest import SMALL_NET, assert_clean_failure

ROOT = Path(__file__).resolve().parents[1]
TIMING_FIELDS = ("samples_per_s", "epoch_seconds")


def train_args(train, out, *extra, epochs=2):
    return ["train-clip", "--train", train, "--out", out, "--epochs", str(epochs)] + [
        "--batch-size",
        "64",
        *SMALL_NET,
        *extra,
    ]


def run_cli_process(*args, env_extra=None, file_size_limit=None, timeout=120):
    """``steve-audio ARGS`` in a child process (for kills, limits and races). The file-size
    limit is set inside the child before the CLI starts, not by a fork hook in this
    multithreaded (JAX) process."""
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", **(env_extra or {})}
    limit = (
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({file_size_limit}, {file_size_limit}));"
        if file_size_limit
        else ""
    )
    launcher = (
        f"import resource, runpy, sys; {limit} sys.argv = ['steve-audio', *sys.argv[1:]]; "
        "runpy.run_module('experiments.main', run_name='__main__')"
    )
    return subprocess.run(
        [sys.executable, "-c", launcher, *[str(a) for a in args]],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def tree_bytes(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished(tmp_path_factory, synthetic_files):
    """A finished 2-epoch CLIP run (checkpoint every epoch), made through the CLI."""
    from experiments.main import main

    out = tmp_path_factory.mktemp("reliability") / "clip"
    args = train_args(synthetic_files["train"], out, "--checkpoint-every", "1")
    assert main([str(a) for a in args]) == 0
    return out


# --- Silent wrong results ---------------------------------------------------------------------


def test_identical_rows_rank_at_chance_not_first():
    same = np.ones((50, 8), np.float32)
    assert (retrieval_ranks(same, same) == 50).all()


def test_eval_on_huge_or_identical_inputs_is_honest(cli, finished, synthetic_files, write_npz):
    with np.load(synthetic_files["val"]) as data:
        audio, video = data["audio"], data["video"]
    base = json.loads(cli("eval-clip", "--run", finished, "--data", synthetic_files["val"]).out)
    huge = write_npz("huge.npz", audio=audio * 1e30, video=video * 1e30)
    result = cli("eval-clip", "--run", finished, "--data", huge)
    assert result.code == 0, result.err
    metrics = json.loads(result.out)
    assert metrics["a2v_r1"] < 0.5 and metrics["a2v_median_rank"] > 1
    assert abs(metrics["a2v_median_rank"] - base["a2v_median_rank"]) < 0.5 * base["a2v_median_rank"]
    same = write_npz(
        "same.npz", audio=np.repeat(audio[:1], 64, 0), video=np.repeat(video[:1], 64, 0)
    )
    metrics = json.loads(cli("eval-clip", "--run", finished, "--data", same).out)
    assert metrics["a2v_r1"] == 0.0 and metrics["v2a_median_rank"] == 64
    overflowing = write_npz("overflow.npz", audio=audio * 1e36, video=video * 1e36)
    result = cli("eval-clip", "--run", finished, "--data", overflowing)
    assert_clean_failure(result, "non-finite embeddings after projection")


def test_goal_refuses_a_wav_with_a_nan_sample(cli, exported, tmp_path):
    from tests.ast_fixtures import small_hf_ast

    small_hf_ast().save_pretrained(tmp_path / "ast")
    samples = np.zeros(16000, np.float32)
    samples[100] = np.nan
    soundfile.write(tmp_path / "nan.wav", samples, 16000, subtype="FLOAT")
    out = tmp_path / "goals.npz"
    result = cli(
        "goal",
        "--wav",
        tmp_path / "nan.wav",
        "--bridge",
        exported,
        "--ast",
        tmp_path / "ast",
        "--out",
        out,
    )
    assert_clean_failure(result, "nan.wav", "1 audio samples are NaN or Inf")
    assert not out.exists()


def test_resume_or_eval_with_another_runs_checkpoint_is_refused(
    cli, finished, synthetic_files, tmp_path
):
    other = tmp_path / "other"
    assert cli(*train_args(synthetic_files["train"], other, "--seed", "9", epochs=1)).code == 0
    mixed = tmp_path / "mixed"
    shutil.copytree(finished, mixed)
    shutil.copy(checkpoint_path(other), checkpoint_path(mixed))
    before = tree_bytes(mixed)
    result = cli(
        *train_args(
            synthetic_files["train"], mixed, "--checkpoint-every", "1", "--resume", epochs=3
        )
    )
    assert_clean_failure(result, "belongs to another run")
    assert_clean_failure(
        cli("eval-clip", "--run", mixed, "--data", synthetic_files["val"]), "belongs to another run"
    )
    assert tree_bytes(mixed) == before


# --- One writer per run directory --------------------------------------------------------------


def test_a_run_held_by_a_live_process_is_refused(cli, finished, synthetic_files, tmp_path):
    run = tmp_path / "held"
    shutil.copytree(finished, run)
    lock = lock_run_dir(run)  # As a running train-clip holds it.
    try:
        result = cli(*train_args(synthetic_files["train"], run, "--resume", epochs=3))
        assert_clean_failure(result, "is in use by process", str(os.getpid()))
        result = cli(*train_args(synthetic_files["train"], run, epochs=3))
        assert_clean_failure(result, "is in use by process")
    finally:
        lock.release()
    # The kernel dropped the lock with the descriptor: the run resumes now.
    assert cli(*train_args(synthetic_files["train"], run, "--resume", epochs=3)).code == 0


def test_two_processes_on_one_new_run_exactly_one_trains(synthetic_files, tmp_path):
    out = tmp_path / "race"
    args = train_args(synthetic_files["train"], out, epochs=1)
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"}
    command = [sys.executable, "-m", "experiments.main", *[str(a) for a in args]]
    children = [
        subprocess.Popen(command, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    try:
        codes, errors = zip(
            *[(c.wait(timeout=120), c.stderr.read()) for c in children], strict=True
        )
    finally:
        for child in children:
            child.kill()
    assert sorted(codes) == [0, 2], errors
    loser = errors[codes.index(2)]
    assert "Traceback" not in loser and loser.count("error:") == 1
    assert json.loads((out / "run.json").read_text())["finished"] is True
    assert not list(tmp_path.glob(".race.new-*"))


# --- Crash-consistent run directories ----------------------------------------------------------


def test_a_failed_first_checkpoint_write_leaves_nothing(synthetic_files, tmp_path):
    out = tmp_path / "limited"

    # 64 KiB: room for run.json, not for the epoch-0 checkpoint.
    result = run_cli_process(*train_args(synthetic_files["train"], out), file_size_limit=65536)
    assert result.returncode == 2, result.stderr
    assert f"{out}/checkpoints/last.npz" in result.stderr and "Traceback" not in result.stderr
    assert not out.exists() and not list(tmp_path.glob(".limited*"))
    # Nothing to clean by hand: the same command, with room, just runs.
    assert run_cli_process(*train_args(synthetic_files["train"], out)).returncode == 0


@pytest.mark.parametrize(
    "point", ["metrics-appended", "checkpoint-unrenamed", "checkpoint-renamed"]
)
def test_kill_9_anywhere_resumes_to_the_uninterrupted_run(
    finished, synthetic_files, tmp_path, point
):
    out = tmp_path / "killed"
    args = train_args(synthetic_files["train"], out, "--checkpoint-every", "1")
    killed = run_cli_process(*args, env_extra={CRASH_ENV: f"{point}:2"})
    assert killed.returncode == -9, killed.stderr
    resumed = run_cli_process(*args, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert not list(out.rglob(".*.tmp"))  # The killed writer's temporary file is gone.
    ours = np.load(checkpoint_path(out))
    theirs = np.load(checkpoint_path(finished))
    for key in theirs.files:
        if key != META_KEY:
            np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)

    def strip(records):
        return [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in records]

    assert strip(read_metrics(out)) == strip(read_metrics(finished))


def test_resume_with_fewer_epochs_changes_nothing(cli, finished, synthetic_files, tmp_path):
    run = tmp_path / "shorter"
    shutil.copytree(finished, run)
    before = tree_bytes(run)
    result = cli(
        *train_args(synthetic_files["train"], run, "--checkpoint-every", "1", "--resume", epochs=1)
    )
    assert_clean_failure(result, "--epochs 1 is fewer than the 2 epochs")
    assert tree_bytes(run) == before


def test_a_torn_last_metrics_line_is_dropped_a_corrupt_one_refused(
    cli, finished, synthetic_files, tmp_path
):
    run = tmp_path / "torn"
    shutil.copytree(finished, run)
    metrics = run / "metrics.jsonl"
    metrics.write_text(metrics.read_text() + '{"epoch": 3, "train_lo')  # A crash mid-append.
    result = cli(
        *train_args(synthetic_files["train"], run, "--checkpoint-every", "1", "--resume", epochs=3)
    )
    assert result.code == 0, result.err
    assert [r["epoch"] for r in read_metrics(run)] == [1, 2, 3]
    for bad_line in ("not json", '{"loss": 1.0}'):
        broken = tmp_path / f"broken{len(bad_line)}"
        shutil.copytree(finished, broken)
        lines = (broken / "metrics.jsonl").read_text().splitlines()
        (broken / "metrics.jsonl").write_text("\n".join([lines[0], bad_line, lines[1]]) + "\n")
        result = cli(*train_args(synthetic_files["train"], broken, "--resume", epochs=3))
        assert_clean_failure(result, "metrics.jsonl: line 2")


# --- No tracebacks: one line and exit code 2 ---------------------------------------------------


def npz_with_members(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, payload in members.items():
            archive.writestr(name, payload)
    return path


def npy_bytes(array) -> bytes:
    import io

    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def test_broken_archives_and_bare_npy_files(cli, synthetic_files, tmp_path):
    audio, video = np.zeros((100, 527), np.float32), np.zeros((100, 512), np.float32)
    readme = npz_with_members(
        tmp_path / "readme.npz",
        {"audio.npy": npy_bytes(audio), "video.npy": npy_bytes(video), "README.txt": b"hello"},
    )
    fake_member = npz_with_members(
        tmp_path / "fake.npz", {"audio.npy": b"not an array", "video.npy": npy_bytes(video)}
    )
    bare = tmp_path / "audio.npy"
    np.save(bare, audio)
    text = tmp_path / "notes.npz"
    text.write_text("just some text\n")
    cases = [
        (readme, ["member 'README.txt' is not an .npy array"]),
        (fake_member, ["member 'audio' is not an .npy array"]),
        (bare, ["bare .npy", "'audio' and 'video'"]),
        (text, ["not an .npz archive"]),
    ]
    for path, fragments in cases:
        assert_clean_failure(cli(*train_args(path, tmp_path / "run")), *fragments)
        args = train_args(synthetic_files["train"], tmp_path / "run", "--val", path)
        assert_clean_failure(cli(*args), *fragments)
        assert not (tmp_path / "run").exists()


def test_unreadable_file_says_permission_denied(cli, tmp_path, monkeypatch, synthetic_files):
    import jaxclip.data.arrays

    def denied(path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    # Root reads mode-000 files anyway, so the permission error is staged at the open call.
    monkeypatch.setattr(jaxclip.data.arrays, "open", denied, raising=False)
    result = cli(*train_args(synthetic_files["train"], tmp_path / "run"))
    assert_clean_failure(result, "permission denied")


def test_torch_files_with_bf16_sparse_or_meta_tensors(cli, synthetic_files, tmp_path):
    with np.load(synthetic_files["train"]) as data:
        audio, video = torch.from_numpy(data["audio"]), torch.from_numpy(data["video"])
    bf16 = tmp_path / "bf16.pt"
    torch.save({"audio": audio.to(torch.bfloat16), "video": video.to(torch.bfloat16)}, bf16)
    assert load_arrays(bf16)["audio"].dtype == np.float32
    assert cli(*train_args(bf16, tmp_path / "ok", epochs=1)).code == 0
    sparse = tmp_path / "sparse.pt"
    torch.save({"audio": audio.to_sparse(), "video": video}, sparse)
    assert_clean_failure(cli(*train_args(sparse, tmp_path / "a")), "sparse")
    meta = tmp_path / "meta.pt"
    torch.save({"audio": torch.empty(512, 527, device="meta"), "video": video}, meta)
    assert_clean_failure(cli(*train_args(meta, tmp_path / "b")), "meta tensor")


BAD_RECORDS = ["[]", "null", "42", '"x"', '{"kind": "clip", "data_fingerprint": "00"}']


@pytest.mark.parametrize("content", BAD_RECORDS)
def test_run_json_that_is_not_a_run_record(
    cli, pipeline, finished, synthetic_files, tmp_path, content
):
    clip = tmp_path / "clip"
    shutil.copytree(finished, clip)
    (clip / "run.json").write_text(content)
    data = synthetic_files["val"]
    commands = [
        train_args(synthetic_files["train"], clip, "--resume", epochs=3),
        ["eval-clip", "--run", clip, "--data", data],
        ["embed", "--run", clip, "--data", data, "--out", tmp_path / "e.npz"],
        ["prior-data", "--clip", clip, "--data", data, "--out", tmp_path / "p.npz"],
        ["export", "--clip", clip, "--prior", pipeline["prior"], "--out", tmp_path / "x"],
    ]
    for command in commands:
        assert_clean_failure(cli(*command), "run.json")
    assert not any((tmp_path / name).exists() for name in ("e.npz", "p.npz", "x"))


@pytest.mark.parametrize("meta", [b"\xff\xfe\x00", b"[1, 2]"])
def test_checkpoint_metadata_that_is_not_utf8_json_object(
    cli, finished, synthetic_files, tmp_path, meta
):
    run = tmp_path / "bad_meta"
    shutil.copytree(finished, run)
    with np.load(checkpoint_path(run)) as checkpoint:
        arrays = {key: checkpoint[key] for key in checkpoint.files}
    arrays[META_KEY] = np.frombuffer(meta, np.uint8)
    save_npz_atomic(checkpoint_path(run), arrays)
    result = cli("eval-clip", "--run", run, "--data", synthetic_files["val"])
    assert_clean_failure(result, "last.npz", "metadata")


def test_broken_hf_ast_directories(cli, exported, tmp_path):
    from tests.ast_fixtures import small_hf_ast

    soundfile.write(tmp_path / "tone.wav", np.zeros(16000, np.float32), 16000)
    good = tmp_path / "good"
    small_hf_ast().save_pretrained(good)
    pickled = tmp_path / "pickled"
    pickled.mkdir()
    shutil.copy(good / "config.json", pickled)
    torch.save(small_hf_ast().state_dict(), pickled / "pytorch_model.bin")
    truncated = tmp_path / "truncated"
    shutil.copytree(good, truncated)
    weights = truncated / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    no_config = tmp_path / "no_config"
    shutil.copytree(good, no_config)
    (no_config / "config.json").unlink()
    for ast, fragment in (
        (pickled, "pickle, which is refused"),
        (truncated, "not a loadable HF AST directory"),
        (no_config, "no config.json"),
    ):
        result = cli(
            "goal",
            "--wav",
            tmp_path / "tone.wav",
            "--bridge",
            exported,
            "--ast",
            ast,
            "--out",
            tmp_path / "g.npz",
        )
        assert_clean_failure(result, fragment)
    assert not (tmp_path / "g.npz").exists()


def test_synth_of_more_rows_than_memory_is_refused_at_once(cli, tmp_path):
    result = cli("synth", "--n", "2000000000", "--out", tmp_path / "big.npz")
    assert_clean_failure(result, "GiB", "lower --n")


@pytest.mark.parametrize(
    "command, flag",
    [
        ("train-clip", "--lr"),
        ("train-clip", "--weight-decay"),
        ("train-prior", "--beta"),
        ("train-prior", "--lr"),
    ],
)
def test_non_finite_options_are_refused(cli, synthetic_files, pipeline, tmp_path, command, flag):
    train = synthetic_files["train"] if command == "train-clip" else pipeline["train"]
    for value in ("inf", "-inf", "nan"):
        result = cli(command, "--train", train, "--out", tmp_path / "run", f"{flag}={value}")
        assert_clean_failure(result, flag, "finite")
        assert not (tmp_path / "run").exists()


def test_torch_named_outputs_are_torch_files(cli, finished, synthetic_files, tmp_path):
    out = tmp_path / "embedded.pt"
    assert cli("embed", "--run", finished, "--data", synthetic_files["val"], "--out", out).code == 0
    loaded = torch.load(out, weights_only=True)
    assert loaded["audio"].shape == (256, 512)
    out = tmp_path / "prior.pth"
    args = ["prior-data", "--clip", finished, "--data", synthetic_files["val"], "--out", out]
    assert cli(*args).code == 0
    assert load_arrays(out)["task"].shape == (256,)  # Read back by the tool's own loader.


def test_odd_messages_now_say_what_is_wrong(cli, finished, synthetic_files, tmp_path, write_npz):
    folder = tmp_path / "a_folder"
    folder.mkdir()
    for command in (
        ["synth", "--n", "10", "--out", folder],
        ["embed", "--run", finished, "--data", synthetic_files["val"], "--out", folder],
        ["prior-data", "--clip", finished, "--data", synthetic_files["val"], "--out", folder],
    ):
        result = cli(*command)
        assert_clean_failure(result, "is a directory")
        assert ".tmp" not in result.err
    assert list(folder.iterdir()) == []
    goals = write_npz("goals.npz", embedding=np.zeros((2, 512), np.float32))
    result = cli(
        "rollout",
        "--goals",
        goals,
        "--steve1-weights",
        "w",
        "--vpt-model",
        "m",
        "--out",
        tmp_path / "r",
    )
    assert_clean_failure(result, "no 'goal' array", "embedding")


def test_library_warnings_never_precede_the_error_line(cli, monkeypatch, tmp_path):
    import experiments.cli.clip
    from jaxclip.errors import UserInputError

    def warn_then(fail):
        def handler(args):
            warnings.warn("a library's noise", UserWarning, stacklevel=1)
            if fail:
                raise UserInputError("the real problem")
            return 0

        return handler

    monkeypatch.setattr(experiments.cli.clip, "run_synth", warn_then(True))
    result = cli("synth", "--n", "1", "--out", tmp_path / "x.npz")
    assert_clean_failure(result, "the real problem")
    assert result.err.strip().count("\n") == 0 and "noise" not in result.err
    monkeypatch.setattr(experiments.cli.clip, "run_synth", warn_then(False))
    with pytest.warns(UserWarning, match="noise"):  # Shown after a success.
        assert cli("synth", "--n", "1", "--out", tmp_path / "x.npz").code == 0


def test_long_wav_is_cut_to_the_ast_input_with_a_warning(cli, exported, tmp_path):
    from policy_bridge.media.audio_io import read_wav_16k_mono
    from policy_bridge.models.fbank import fbank_input_samples
    from tests.ast_fixtures import small_hf_ast

    small_hf_ast().save_pretrained(tmp_path / "ast")
    rng = np.random.default_rng(0)
    long_clip = (0.1 * rng.standard_normal(16000 * 600)).astype(np.float32)  # 10 minutes.
    soundfile.write(tmp_path / "long.wav", long_clip, 16000)
    waveform, notes = read_wav_16k_mono(tmp_path / "long.wav", max_samples=fbank_input_samples())
    assert waveform.shape[0] == fbank_input_samples() == 164_080
    np.testing.assert_allclose(waveform, long_clip[:164_080], atol=1e-4)
    assert any("600.0 s long" in note for note in notes)
    result = cli(
        "goal",
        "--wav",
        tmp_path / "long.wav",
        "--bridge",
        exported,
        "--ast",
        tmp_path / "ast",
        "--out",
        tmp_path / "g.npz",
    )
    assert result.code == 0 and "only its first 10.26 s are used" in result.err


def test_predict_goal_needs_no_video(cli, pipeline, write_npz, tmp_path):
    with np.load(pipeline["val"]) as data:
        audio_only = write_npz("audio_only.npz", audio=data["audio"])
    out = tmp_path / "goals.npz"
    result = cli("predict-goal", "--run", pipeline["prior"], "--data", audio_only, "--out", out)
    assert result.code == 0, result.err
    with np.load(out) as goals:
        assert goals["goal"].shape == (256, 512)


def seed_options():
    """Every (command, --flag) of the CLI whose value seeds a generator, found by name."""
    from experiments.cli.parser import build_parser

    commands = next(a for a in build_parser()._actions if a.dest == "command").choices
    return sorted(
        (name, option)
        for name, command in commands.items()
        for action in command._actions
        for option in action.option_strings
        if "seed" in option
    )


def test_every_seed_option_is_found():
    options = {option for _, option in seed_options()}
    commands = {command for command, _ in seed_options()}
    assert {"--seed", "--world-seed", "--seeds"} <= options
    assert {
        "synth",
        "train-clip",
        "split",
        "train-prior",
        "encoders",
        "goal",
        "rollout",
    } <= commands


@pytest.mark.parametrize("command, option", seed_options())
@pytest.mark.parametrize("value", ["18446744073709551616", "-1"])
def test_an_out_of_range_seed_is_one_line_on_every_command(cli, tmp_path, command, option, value):
    result = cli(command, option, value)
    assert result.code == 2 and "Traceback" not in result.err
    assert f"argument {option}: must be an integer seed in [0, 9223372036854775807]" in result.err
