"""Fast tests that pin the small decisions of the memory estimate, the TensorBoard purge and
the split, each against numbers worked out by hand, so that a mutation tool's every change
to them fails here in milliseconds rather than in a whole training run."""

import inspect
import os
import types

import pytest

from experiments.cli.arguments import flag_of
from jaxclip import memory
from jaxclip.data.split import check_shares, split_episodes
from jaxclip.errors import UserInputError
from jaxclip.train.scalars import purge_step


def test_step_estimate_by_hand():
    # Two weights, 3x4 and 4x2, with their biases, 5 other parameters: 12 + 4 + 8 + 2 + 5 = 31.
    estimate = memory.step_estimate([(3, 4), (4, 2)], vectors=5, batch_size=8, extra_per_step=7)
    assert estimate == {
        "state": 3 * 4 * 31,  # Parameters and AdamW's two moments, float32.
        "gradients": 4 * 31,
        "activations": 2 * 4 * 8 * ((3 + 4) + (4 + 2)) + 7,
    }


ESTIMATE = {"state": 100, "gradients": 20, "activations": 60}


@pytest.mark.parametrize(
    ("devices", "sharing", "copies", "expected"),
    [
        (1, 1, 1, 180),
        (3, 1, 1, 140),  # The activations split over 3 devices: 100 + 20 + 20.
        (3, 3, 1, 420),  # Three CPU devices share the host's memory: three times that.
        (3, 3, 2, 840),  # Two trials side by side.
        (4, 1, 1, 135),  # 60 // 4.
    ],
)
def test_needed_bytes_by_hand(devices, sharing, copies, expected):
    assert memory.needed_bytes(ESTIMATE, devices, sharing, copies) == expected
    if copies == 1:
        assert memory.needed_bytes(ESTIMATE, devices, sharing) == expected  # One run.


def test_step_estimate_holds_nothing_else_unless_told():
    assert memory.step_estimate([(2, 2)], vectors=0, batch_size=1)["activations"] == 2 * 4 * 4


def cpu(index=0):
    return types.SimpleNamespace(platform="cpu", process_index=index)


def test_check_fits_sums_the_cpu_devices_of_this_process_only():
    def host(free):
        return lambda: free

    memory.check_fits(ESTIMATE, [cpu(), cpu(), cpu()], advice="x", host_available=host(420))
    with pytest.raises(UserInputError) as refused:  # Exactly 420 fits; 419 does not.
        memory.check_fits(
            ESTIMATE, [cpu(), cpu(), cpu()], advice="use fewer", host_available=host(419)
        )
    assert str(refused.value) == (
        "training needs about 420 B (state 100 B, gradients 20 B, activations 60 B), more than "
        "the host's available memory (419 B); use fewer"
    )
    # Devices of another process: the batch splits over all 4, the host holds this one's 3.
    mixed = [cpu(0), cpu(1), cpu(0), cpu(0)]
    memory.check_fits(ESTIMATE, mixed, advice="x", host_available=host(3 * 135))
    with pytest.raises(UserInputError, match="needs about 405 B"):
        memory.check_fits(ESTIMATE, mixed, advice="x", host_available=host(3 * 135 - 1))


def test_check_fits_for_trials_and_an_accelerator(monkeypatch):
    gpu = types.SimpleNamespace(
        platform="gpu", process_index=0, memory_stats=lambda: {"bytes_limit": 359}
    )
    with pytest.raises(UserInputError) as refused:
        memory.check_fits(ESTIMATE, [gpu], copies=2, advice="fewer trials")
    assert str(refused.value) == (
        "training needs about 360 B for 2 trials (state 200 B, gradients 40 B, activations "
        "120 B), more than one gpu device's memory (359 B); fewer trials"
    )
    roomy = types.SimpleNamespace(
        platform="gpu", process_index=0, memory_stats=lambda: {"bytes_limit": 360}
    )
    memory.check_fits(ESTIMATE, [roomy, roomy], copies=2, advice="x")  # Each holds its own.
    unknown = types.SimpleNamespace(platform="gpu", process_index=0, memory_stats=lambda: None)
    memory.check_fits(ESTIMATE, [unknown], copies=10**9, advice="x")  # No limit known: go.


def test_device_memory_bytes():
    assert memory.device_memory_bytes(cpu(), lambda: 77) == 77
    for function in (memory.device_memory_bytes, memory.check_fits):  # This host's, by default.
        default = inspect.signature(function).parameters["host_available"].default
        assert default is memory.available_memory_bytes
    gpu = types.SimpleNamespace(platform="gpu", memory_stats=lambda: {"bytes_limit": 5})
    assert memory.device_memory_bytes(gpu) == 5


def test_available_memory_reads_mem_available_in_kib(tmp_path, monkeypatch):
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       16 kB\nMemFree:         3 kB\nMemAvailable:   12 kB\n")
    assert memory.available_memory_bytes(str(meminfo)) == 12 * 1024
    pages = {"SC_AVPHYS_PAGES": 6, "SC_PAGE_SIZE": 4096}
    monkeypatch.setattr(os, "sysconf", lambda name: pages[name])
    assert memory.available_memory_bytes(str(tmp_path / "none")) == 6 * 4096
    meminfo.write_text("MemTotal:       16 kB\n")  # No MemAvailable line: the free pages.
    assert memory.available_memory_bytes(str(meminfo)) == 6 * 4096
    pages["SC_AVPHYS_PAGES"] = 0
    assert memory.available_memory_bytes(str(tmp_path / "none")) is None


def test_available_memory_reads_the_kernels_meminfo_by_default(tmp_path, monkeypatch):
    import builtins

    opened = []
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemAvailable:   3 kB\n")
    real_open = builtins.open

    def recording_open(path, *args, **kwargs):
        opened.append(path)
        return real_open(meminfo, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", recording_open)
    assert memory.available_memory_bytes() == 3 * 1024
    assert opened == ["/proc/meminfo"]


@pytest.mark.parametrize(
    ("size", "shown"),
    [
        (0, "0 B"),
        (1023, "1023 B"),
        (1024, "1 KiB"),
        (1536, "1.5 KiB"),
        (1024**2 - 1, "1.02e+03 KiB"),
        (1024**2, "1 MiB"),
        (5 * 1024**2 // 4, "1.25 MiB"),
        (3 * 1024**3, "3 GiB"),
        (2048 * 1024**3, "2.05e+03 GiB"),
    ],
)
def test_format_size(size, shown):
    assert memory.format_size(size) == shown


def test_a_resume_purges_from_its_first_epoch_on():
    assert purge_step(1) is None  # A fresh run.
    assert purge_step(2) == 2  # Resumed after epoch 1's checkpoint.
    assert purge_step(7) == 7


def test_split_counts_by_hand():
    # 10 episodes, 25 % val: 2.5 rounds to 2 (to even), 15 % test: 1.5 rounds to 2.
    sides = split_episodes(list(range(10)), 0.25, 0.15, seed=0)
    assert (len(sides["val"]), len(sides["test"]), len(sides["train"])) == (2, 2, 6)
    # 7 episodes, 10 % each: 0.7 rounds to 1, as does the floor of 1.
    sides = split_episodes(list(range(7)), 0.1, 0.1, seed=0)
    assert (len(sides["val"]), len(sides["test"]), len(sides["train"])) == (1, 1, 5)
    # 9 episodes, 0.8 of them val: 7 would leave test and train nothing; val gets 7, test 1.
    sides = split_episodes(list(range(9)), 0.8, 0.1, seed=0)
    assert (len(sides["val"]), len(sides["test"]), len(sides["train"])) == (7, 1, 1)
    # Too large a share is cut to leave each later side, and train, an episode: val 90 % of
    # 10 gets 8; val 50 % and test 60 % of 10: test gets the 4 that val leaves, less train's.
    sides = split_episodes(list(range(10)), 0.9, 0.1, seed=0)
    assert (len(sides["val"]), len(sides["test"]), len(sides["train"])) == (8, 1, 1)
    sides = split_episodes(list(range(10)), 0.5, 0.6, seed=0)
    assert (len(sides["val"]), len(sides["test"]), len(sides["train"])) == (5, 4, 1)
    # A side without a share gets no episode.
    assert split_episodes(list(range(4)), 0.5, 0.0, seed=0)["test"] == []
    with pytest.raises(UserInputError) as refused:
        split_episodes([3, 3, 5], 0.1, 0.1, seed=0)
    assert str(refused.value) == (
        "2 episodes cannot make 3 splits; every split needs a whole episode (video) of its own"
    )
    split_episodes([3, 4, 5], 0.1, 0.1, seed=0)  # Three episodes make three splits.


def test_the_seed_decides_the_split():
    episodes = list(range(30))
    assert split_episodes(episodes, 0.2, 0.2, seed=7) == split_episodes(episodes, 0.2, 0.2, seed=7)
    assert split_episodes(episodes, 0.2, 0.2, seed=7) != split_episodes(episodes, 0.2, 0.2, seed=8)


def test_check_shares_line_and_its_edges():
    rows = {"train": 80, "val": 10, "test": 10}
    asked = {"train": 0.8, "val": 0.1, "test": 0.1}
    assert check_shares(rows, asked, 0.0) == (
        "train 80 rows (80%, asked 80%), val 10 rows (10%, asked 10%), test 10 rows (10%, "
        "asked 10%)"
    )
    # Exactly the tolerance away is within it; a hair more is not.
    check_shares({"train": 70, "val": 20, "test": 10}, asked, 0.1 + 1e-12)
    with pytest.raises(UserInputError) as refused:
        check_shares({"train": 80, "val": 11, "test": 9}, asked, 0.005)
    assert refused.value.render(flag_of) == (
        "split: val would get 11% of the rows, not 10% within --tolerance 0.005 (train 80 rows "
        "(80%, asked 80%), val 11 rows (11%, asked 10%), test 9 rows (9%, asked 10%)); whole "
        "episodes are too coarse here: add episodes, change --val/--test or widen --tolerance"
    )
    with pytest.raises(UserInputError, match="test would be empty"):
        check_shares({"train": 90, "val": 10, "test": 0}, asked, 0.5)
    check_shares({"train": 90, "val": 10, "test": 0}, {**asked, "test": 0.0}, 0.5)


class RecordingWriter:
    """Stands in for tensorboardX's SummaryWriter and records what it was asked."""

    made = []

    def __init__(self, log_dir, purge_step=None):
        self.log_dir, self.purge_step, self.scalars, self.flushes = log_dir, purge_step, [], 0
        self.closed = False
        RecordingWriter.made.append(self)

    def add_scalar(self, tag, value, step):
        self.scalars.append((tag, value, step))

    def flush(self):
        self.flushes += 1

    def close(self):
        self.closed = True


def test_scalar_log_writes_each_numeric_field_at_its_epoch(tmp_path):
    from jaxclip.train.scalars import ScalarLog

    RecordingWriter.made.clear()
    log = ScalarLog(tmp_path / "tb", 3, make_writer=RecordingWriter)
    log.write({"epoch": 3, "loss": 1.5, "steps": 7, "nan_ok": True, "note": "x"})
    (writer,) = RecordingWriter.made
    assert writer.log_dir == str(tmp_path / "tb") and writer.purge_step == 3
    assert writer.scalars == [("loss", 1.5, 3), ("steps", 7, 3)]  # No bool, str or epoch.
    assert writer.flushes == 1  # A watcher sees each epoch as it ends.
    assert not writer.closed
    log.close()
    assert writer.closed


def test_scalar_log_writes_real_event_files(tmp_path):
    pytest.importorskip("tensorboardX")
    from jaxclip.train.scalars import ScalarLog
    from tests.test_tensorboard import event_pb2, read_records, read_scalars

    log = ScalarLog(tmp_path / "tb", 3)
    log.write({"epoch": 3, "loss": 1.5, "steps": 7})
    log.close()
    assert read_scalars(tmp_path / "tb") == {3: {"loss": [1.5], "steps": [7.0]}}
    (events,) = (tmp_path / "tb").glob("events.out.tfevents.*")
    starts = [
        event.step
        for event in map(event_pb2.Event.FromString, read_records(events))
        if event.HasField("session_log") and event.session_log.status == 1
    ]
    assert starts == [3]  # A resume at epoch 3 hides what an earlier try wrote from there on.


def test_check_scalar_dir(tmp_path, monkeypatch):
    from jaxclip.train.scalars import check_scalar_dir

    check_scalar_dir(None)
    check_scalar_dir(tmp_path / "new")  # Not there yet: made by the writer.
    check_scalar_dir(tmp_path)
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserInputError, match="^tensorboard .*file: exists and is not a dir"):
        check_scalar_dir(tmp_path / "file")
    import builtins

    real_import = builtins.__import__

    def no_tensorboardx(name, *args, **kwargs):
        if name == "tensorboardX":
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_tensorboardx)
    with pytest.raises(UserInputError, match="^tensorboard needs tensorboardX: pip install"):
        check_scalar_dir(tmp_path)


def test_content_of_rows_groups_copies_with_their_original(tmp_path, capsys):
    import json

    import numpy as np

    from jaxclip.data.split import content_of_rows

    sources = [
        {"path": "a", "episode": 0, "status": "done", "hash": "h1", "rows": 2},
        {"path": "b", "episode": 1, "status": "done", "hash": "h2", "rows": 1},
        {"path": "c", "episode": 2, "status": "done", "hash": "h1", "rows": 2},  # A copy of a.
        {"path": "d", "episode": 3, "status": "skipped", "hash": None},
        {"path": "e", "episode": 4, "status": "done", "hash": "h2", "rows": 1},  # Of b.
    ]
    manifest = {"settings": {}, "encoders": {}, "sources": sources}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    episodes = np.array([0, 0, 1, 2, 2, 4, 9])  # 9: a row of no listed episode keeps its own.
    assert content_of_rows(tmp_path, episodes).tolist() == [0, 0, 1, 0, 0, 1, 9]
    warning = (
        f"warning: {tmp_path}: episodes 2, 4 repeat the content of earlier episodes; each copy "
        "stays on its original's side"
    )
    assert warning in capsys.readouterr().err
    assert content_of_rows(tmp_path, np.array([0, 1])).tolist() == [0, 1]
    assert capsys.readouterr().err == ""  # No copy among these rows: no warning.
    empty = np.zeros(0, np.int32)
    assert content_of_rows(tmp_path, empty) is empty
    plain = tmp_path / "pairs.npz"
    assert content_of_rows(plain, episodes) is episodes  # Not a DS/: episodes as they are.


class ListQueue:
    """A decode worker's queue, already filled: get() hands out its messages in order."""

    def __init__(self, messages):
        self.messages = list(messages)

    def get(self, timeout):
        import queue

        if not self.messages:
            raise queue.Empty
        return self.messages.pop(0)


def test_a_worker_that_fails_mid_video_skips_the_video_not_ends_it():
    """A decode error after some frames is a skip of the whole video (MediaError), never
    the video's end: the encoder must not build a shard of half its frames."""
    import numpy as np

    from policy_bridge.dataset.decode import _Messages
    from policy_bridge.media.timeline import MediaError

    alive = types.SimpleNamespace(is_alive=lambda: True, exitcode=None)
    chunk = (np.array([0, 2]), np.zeros((2, 160, 256, 3), np.uint8))
    messages = _Messages(
        ListQueue([("prepared", 4, "p"), ("frames", 4, chunk), ("skipped", 4, "corrupt")]),
        alive,
        4,
    )
    assert messages.next() == ("prepared", "p")
    frames = messages.frames()
    assert [tick for tick, _ in (next(frames), next(frames))] == [0, 2]
    with pytest.raises(MediaError, match="corrupt"):
        next(frames)
    ended = _Messages(ListQueue([("frames", 4, chunk), ("end", 4, None)]), alive, 4)
    assert [tick for tick, _ in ended.frames()] == [0, 2]
    with pytest.raises(RuntimeError, match="sent episode 5, not 4"):
        _Messages(ListQueue([("prepared", 5, "p")]), alive, 4).next()
    with pytest.raises(RuntimeError, match="failed on episode 4:\ntrace"):
        _Messages(ListQueue([("failed", 4, "trace")]), alive, 4).next()
    dead = types.SimpleNamespace(is_alive=lambda: False, exitcode=-9)
    with pytest.raises(RuntimeError, match=r"decode worker stopped \(exit code -9\)"):
        _Messages(ListQueue([]), dead, 4).next()


def test_apply_in_chunks_compiles_once_for_a_ragged_last_chunk():
    import jax
    import numpy as np

    from jaxclip.train.chunked import apply_in_chunks

    traces = []

    @jax.jit
    def double(x):
        traces.append(x.shape)  # Runs when traced, not when called.
        return 2 * x

    out = apply_in_chunks(double, np.arange(10.0).reshape(10, 1), chunk_size=4)
    assert out.ravel().tolist() == [2.0 * i for i in range(10)]
    assert traces == [(4, 1)]  # The last 2 rows padded to a chunk of 4, not traced anew.


def test_every_planted_bug_of_make_mutate_still_finds_its_line():
    # ``make mutate`` plants each bug by replacing a pattern that must occur exactly once; a
    # refactor that moves the line would leave the mutation testing nothing.
    from tests.mutation_check import ALL_MUTATIONS, ROOT

    counts = {m.name: (ROOT / m.path).read_text().count(m.pattern) for m in ALL_MUTATIONS}
    assert {name: count for name, count in counts.items() if count != 1} == {}
    assert len(counts) == len(ALL_MUTATIONS)  # Every name says which bug it is.


def test_every_mutant_caught_elsewhere_names_a_test_that_exists():
    # tests/mutmut_modules.py runs each listed test on its mutant; a renamed test would be
    # "no such test" there, and the mutant a survivor.
    from tests.mutmut_modules import ELSEWHERE, ROOT, catching_tests

    missing = []
    for name, test in catching_tests(ELSEWHERE).items():
        path, _, function = test.partition("::")
        source = (ROOT / path).read_text() if (ROOT / path).is_file() else ""
        if f"def {function.partition('[')[0]}(" not in source:
            missing.append(f"{name}: {test}")
    assert missing == []
