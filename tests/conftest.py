"""Shared fixtures: small configs, synthetic datasets and an in-process CLI runner."""

import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# The suite's own process has one CPU device, started here, so a sweep run in process leaves
# it as it is (the sweep command splits a fresh process's CPU into one device per core);
# tests of several devices run their own processes.
jax.config.update("jax_num_cpu_devices", 1)
jax.devices()
# Many tests compile the same programs (runs that differ only in traced hyperparameters, the
# same small nets again and again): XLA's persistent cache, keyed by the program's text and
# the compile options, compiles each once per suite run.
_CACHE = Path(os.environ.get("STEVE_AUDIO_TEST_JAX_CACHE", "/tmp/steve-audio-test-jax-cache"))
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

from hypothesis import settings  # noqa: E402

# Property tests draw a bounded number of examples from a fixed seed: a CI run is the same
# run each time; HYPOTHESIS_PROFILE=explore draws many more, from fresh seeds.
settings.register_profile("ci", max_examples=60, derandomize=True, deadline=None)
settings.register_profile("explore", max_examples=2000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

import jaxclip  # noqa: E402
from experiments.main import main  # noqa: E402
from jaxclip.data.synth import synthesize  # noqa: E402
from jaxclip.fileio import save_npz_atomic  # noqa: E402

jaxclip.enable_fast_cpu_prng()  # As the CLI does, before any test's first draw.

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SMALL_NET = ["--hidden-dim", "32", "--num-layers", "3"]
SMALL_PRIOR = ["--hidden-dim", "32", "--latent-dim", "8", "--batch-size", "64"]


class CliResult:
    def __init__(self, code: int, out: str, err: str):
        self.code, self.out, self.err = code, out, err

    def error_lines(self) -> list[str]:
        return [line for line in self.err.splitlines() if line.startswith("error:")]


@pytest.fixture
def cli(capsys):
    """Runs ``steve-audio ARGS`` in process; returns code, stdout and stderr."""

    def run(*args) -> CliResult:
        capsys.readouterr()
        try:
            code = main([str(a) for a in args])
        except SystemExit as exit_:  # argparse errors exit 2 by themselves.
            code = exit_.code
        captured = capsys.readouterr()
        return CliResult(code, captured.out, captured.err)

    return run


@pytest.fixture(scope="session")
def synthetic_files(tmp_path_factory) -> dict[str, Path]:
    """Small train/val splits with disjoint episodes of one synthetic world."""
    root = tmp_path_factory.mktemp("synthetic")
    files = {}
    for name, (n, seed) in {"train": (512, 1), "val": (256, 2)}.items():
        files[name] = root / f"{name}.npz"
        save_npz_atomic(files[name], synthesize(n, seed))
    return files


def write_dataset_dir(root: Path, pairs: dict[str, np.ndarray], bounds) -> Path:
    """``pairs`` as a build-dataset DS/ with one finished shard per ``(start, stop)`` of rows."""
    from jaxclip.data.dataset_dir import DONE, MANIFEST_FILE, shard_path

    for episode, (start, stop) in enumerate(bounds):
        rows = {key: value[start:stop] for key, value in pairs.items()}
        shard_path(root, episode).parent.mkdir(parents=True, exist_ok=True)
        save_npz_atomic(shard_path(root, episode), rows)
    sources = [
        {"path": f"v{episode}.mp4", "hash": f"{episode:032x}", "episode": episode,
         "status": DONE, "rows": stop - start}
        for episode, (start, stop) in enumerate(bounds)
    ]  # fmt: skip
    manifest = {"settings": {}, "encoders": {}, "sources": sources}
    (root / MANIFEST_FILE).write_text(json.dumps(manifest))
    return root


def assert_clean_failure(result: CliResult, *fragments: str) -> None:
    """Exit code 2, one ``error:`` line naming the problem, and no traceback."""
    assert result.code == 2, (result.code, result.err)
    assert "Traceback" not in result.err
    lines = result.error_lines()
    assert len(lines) == 1, result.err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.fixture
def write_npz(tmp_path):
    def write(name: str, **arrays) -> Path:
        path = tmp_path / name
        with open(path, "wb") as handle:
            np.savez(handle, **arrays)
        return path

    return write


@pytest.fixture(scope="session")
def pipeline(tmp_path_factory, synthetic_files):
    """train-clip -> prior-data (train and val) -> train-prior, through the real CLI."""
    from experiments.main import main

    root = tmp_path_factory.mktemp("pipeline")
    clip, prior = root / "clip", root / "prior"
    steps = [
        [
            "train-clip",
            "--train",
            synthetic_files["train"],
            "--out",
            clip,
            "--epochs",
            "2",
            "--batch-size",
            "64",
            *SMALL_NET,
        ],
        [
            "prior-data",
            "--clip",
            clip,
            "--data",
            synthetic_files["train"],
            "--out",
            root / "p_train.npz",
        ],
        [
            "prior-data",
            "--clip",
            clip,
            "--data",
            synthetic_files["val"],
            "--out",
            root / "p_val.npz",
        ],
        [
            "train-prior",
            "--train",
            root / "p_train.npz",
            "--val",
            root / "p_val.npz",
            "--out",
            prior,
            "--epochs",
            "3",
            *SMALL_PRIOR,
        ],
    ]
    for step in steps:
        assert main([str(a) for a in step]) == 0, step
    return {
        "root": root,
        "clip": clip,
        "prior": prior,
        "train": root / "p_train.npz",
        "val": root / "p_val.npz",
    }


def export_args(pipeline, out, *extra) -> list:
    return [
        "export",
        "--clip",
        pipeline["clip"],
        "--prior",
        pipeline["prior"],
        "--out",
        out,
        *extra,
    ]


@pytest.fixture(scope="session")
def exported(pipeline, tmp_path_factory) -> Path:
    """``steve-audio export`` of the pipeline's runs."""
    out = tmp_path_factory.mktemp("export")
    assert main([str(a) for a in export_args(pipeline, out)]) == 0
    return out


def run_python(code: str, *arguments: str, env_extra=None) -> tuple:
    """Runs ``code`` in a fresh interpreter (a device count is fixed at JAX's start), with
    ``env_extra`` in its environment; returns the JSON its last stdout line prints, and its
    stderr."""
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2", **(env_extra or {})}
    result = subprocess.run(
        [sys.executable, "-c", code, *arguments],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1]), result.stderr


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """A sweep's data, once per test module: 300 synthetic training pairs, 128 validation."""
    from jaxclip.data.synth import synthesize
    from jaxclip.fileio import save_npz_atomic

    root = tmp_path_factory.mktemp("sweep_data")
    save_npz_atomic(root / "train.npz", synthesize(300, seed=1))
    save_npz_atomic(root / "val.npz", synthesize(128, seed=2))
    return root
