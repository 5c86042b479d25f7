"""``--data-on host``: a dataset streamed from host memory (or a memory map) in chunks of
steps trains bitwise what the device-resident dataset trains."""

import json
from pathlib import Path

import numpy as np
import pytest

from experiments.cli.arguments import byte_size
from jaxclip.data.arrays import load_npy_dir, read_rows
from jaxclip.data.dataset_dir import shard_path
from jaxclip.data.pairs import load_arrays
from jaxclip.data.row_shards import RowShards
from jaxclip.data.synth import synthesize
from jaxclip.fileio import save_npz_atomic
from jaxclip.train.checkpoint import META_KEY
from jaxclip.train.rundir import checkpoint_path
from tests.conftest import SMALL_NET, SMALL_PRIOR, assert_clean_failure, write_dataset_dir

# 600 rows at batch 64: 9 full batches and a 24-row tail. A budget of 3 steps' batches gives
# chunks of one step (two in flight); 10 gives 5 steps, so the last chunk is shorter (4).
ROW_BYTES = (527 + 512) * 4
BUDGETS = {"one-step chunks": 2 * 64 * ROW_BYTES + 1, "uneven chunks": 10 * 64 * ROW_BYTES}


def arrays_of(run_dir, which="last") -> dict:
    with np.load(checkpoint_path(run_dir, which)) as checkpoint:
        return {k: checkpoint[k] for k in checkpoint.files if k != META_KEY}


def assert_bitwise(ours, theirs):
    assert ours.keys() == theirs.keys()
    for key in ours:
        np.testing.assert_array_equal(ours[key], theirs[key], err_msg=key)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """The same 600 pairs as an .npz and as a directory of memory-mappable .npy files."""
    root = tmp_path_factory.mktemp("stream")
    pairs = synthesize(600, seed=3)
    save_npz_atomic(root / "pairs.npz", pairs)
    (root / "npy").mkdir()
    for key in ("audio", "video"):
        np.save(root / "npy" / f"{key}.npy", pairs[key])
    return root


def clip_args(train, out, *extra):
    return [
        "train-clip", "--train", train, "--out", out, "--epochs", "2", "--batch-size", "64",
        *SMALL_NET, "--checkpoint-every", "1", *extra,
    ]  # fmt: skip


@pytest.mark.parametrize("recipe", ["default", "original"])
@pytest.mark.parametrize("budget", BUDGETS)
def test_host_streaming_trains_bitwise_what_the_device_trains(cli, data, tmp_path, recipe, budget):
    device = cli(
        *clip_args(data / "pairs.npz", tmp_path / "d", "--recipe", recipe, "--data-on", "device")
    )
    assert device.code == 0, device.err
    host = cli(
        *clip_args(data / "npy", tmp_path / "h", "--recipe", recipe, "--data-on", "host"),
        "--device-data-budget", str(BUDGETS[budget]),
    )  # fmt: skip
    assert host.code == 0, host.err
    assert "streamed to the device in chunks of" in host.err
    assert_bitwise(arrays_of(tmp_path / "h"), arrays_of(tmp_path / "d"))
    metrics = [
        [
            json.loads(line)["train_loss"]
            for line in (run / "metrics.jsonl").read_text().splitlines()
        ]
        for run in (tmp_path / "h", tmp_path / "d")
    ]
    assert metrics[0] == metrics[1]


def test_prior_host_streaming_is_bitwise_too(cli, pipeline, tmp_path):
    # 512 rows at 48: 10 full batches in chunks of 3 steps, then a 32-row partial batch, whose
    # z must come from its own step's key on both paths (the prior draws noise every step).
    runs = {}
    for where in ("device", "host"):
        runs[where] = tmp_path / where
        result = cli(
            "train-prior", "--train", pipeline["train"], "--val", pipeline["val"],
            "--out", runs[where], "--epochs", "3", *SMALL_PRIOR, "--recipe", "original",
            "--batch-size", "48", "--data-on", where, "--device-data-budget", "1200KB",
        )  # fmt: skip
        assert result.code == 0, result.err
    for which in ("last", "best"):
        assert_bitwise(arrays_of(runs["host"], which), arrays_of(runs["device"], which))


def test_auto_streams_when_the_data_exceeds_the_budget(cli, data, tmp_path):
    small = cli(*clip_args(data / "npy", tmp_path / "a", "--device-data-budget", "1MB"))
    assert small.code == 0, small.err
    assert "stays on the host" in small.err
    large = cli(*clip_args(data / "npy", tmp_path / "b", "--device-data-budget", "1GB"))
    assert large.code == 0, large.err
    assert "stays on the host" not in large.err
    assert_bitwise(arrays_of(tmp_path / "a"), arrays_of(tmp_path / "b"))


def test_bad_budgets_are_refused_before_anything_is_written(cli, data, tmp_path):
    out = tmp_path / "run"
    result = cli(
        *clip_args(data / "npy", out, "--data-on", "host", "--device-data-budget", "300KB")
    )
    assert_clean_failure(result, "--device-data-budget", "too small for one step's batch")
    assert not out.exists()
    result = cli(*clip_args(data / "npy", out, "--device-data-budget", "lots"))
    assert_clean_failure(result, "--device-data-budget", "256MB")
    assert not out.exists()


@pytest.mark.parametrize(
    ("text", "size"), [("1MB", 2**20), ("256MB", 256 * 2**20), ("4GB", 4 * 2**30), ("1.5KiB", 1536)]
)
def test_sizes_read_as_powers_of_1024(text, size):
    assert byte_size(text) == size


def mapped_kib(path) -> int:
    """KiB of ``path``'s pages mapped into this process (its memory maps' Rss)."""
    total, current = 0, None
    with open("/proc/self/smaps") as smaps:
        for line in smaps:
            fields = line.split()
            if fields and "-" in fields[0] and not fields[0].endswith(":"):
                current = fields[5] if len(fields) > 5 else None
            elif fields and fields[0] == "Rss:" and current == str(path):
                total += int(fields[1])
    return total


@pytest.mark.skipif(not Path("/proc/self/smaps").exists(), reason="needs Linux's /proc")
def test_rows_of_a_memory_map_are_read_without_mapping_its_pages(tmp_path):
    rng = np.random.default_rng(0)
    rows_in_memory = rng.standard_normal((20_000, 48), np.float32)
    np.save(tmp_path / "audio.npy", rows_in_memory)
    mapped = load_npy_dir(tmp_path)["audio"]
    wanted = rng.permutation(20_000)[:3_000]
    # The oracle is numpy's own indexing of the array in memory, slices and strides included.
    np.testing.assert_array_equal(read_rows(mapped, wanted), rows_in_memory[wanted])
    part = np.array([0, 7, 4_999, 3])
    np.testing.assert_array_equal(
        read_rows(mapped[5_000:10_000], part), rows_in_memory[5_000:10_000][part]
    )
    np.testing.assert_array_equal(read_rows(mapped[1::3], part), rows_in_memory[1::3][part])
    assert read_rows(mapped, np.array([], np.int64)).shape == (0, 48)
    assert mapped_kib(tmp_path / "audio.npy") == 0  # Not one page of the map was touched...
    mapped[wanted]  # ...where indexing through the map faults its pages in.
    assert mapped_kib(tmp_path / "audio.npy") > 0


@pytest.fixture(scope="module")
def dataset_dir(data):
    """The same 600 pairs as a build-dataset DS/ of three shards (200, 150 and 250 rows)."""
    with np.load(data / "pairs.npz") as archive:
        pairs = {key: archive[key] for key in archive.files}
    return write_dataset_dir(data / "DS", pairs, [(0, 200), (200, 350), (350, 600)])


def test_a_dataset_dir_streams_from_its_mapped_shards_bitwise(cli, data, dataset_dir, tmp_path):
    budget = ["--device-data-budget", str(BUDGETS["uneven chunks"])]
    streamed = cli(*clip_args(dataset_dir, tmp_path / "ds", "--data-on", "host", *budget))
    assert streamed.code == 0, streamed.err
    on_device = cli(*clip_args(data / "pairs.npz", tmp_path / "npz", "--data-on", "device"))
    assert on_device.code == 0, on_device.err
    assert_bitwise(arrays_of(tmp_path / "ds"), arrays_of(tmp_path / "npz"))


@pytest.mark.skipif(not Path("/proc/self/smaps").exists(), reason="needs Linux's /proc")
def test_a_mapped_dataset_dir_is_read_without_loading_or_mapping_it(data, dataset_dir):
    mapped = load_arrays(dataset_dir, mapped=True)
    with np.load(data / "pairs.npz") as archive:
        whole = archive["audio"]
    audio = mapped["audio"]
    assert isinstance(audio, RowShards) and all(isinstance(p, np.memmap) for p in audio.parts)
    assert audio.shape == whole.shape and audio.nbytes == whole.nbytes
    rows = np.random.default_rng(1).permutation(600)[:300]  # Across all three shards.
    np.testing.assert_array_equal(read_rows(audio, rows), whole[rows])
    for episode in range(3):  # The gather read the shards' files, not their maps.
        assert mapped_kib(shard_path(dataset_dir, episode)) == 0
    # What validation, fingerprints and a device placement read: slices, masks, the whole.
    np.testing.assert_array_equal(audio[190:360], whole[190:360])
    np.testing.assert_array_equal(audio[whole[:, 0] > 0], whole[whole[:, 0] > 0])
    np.testing.assert_array_equal(np.asarray(audio), whole)
