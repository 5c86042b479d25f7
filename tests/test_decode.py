"""The decode workers' side of a build, run in this process so that it is fast and seen whole.

Oracles that are not the code under test: the messages a worker must send for a video of
known length (its windows and ticks worked out by hand from how it was written), hand-made
stream spans, and fake queues, processes and contexts that record what they were given.
"""

import queue
import threading
import types
from multiprocessing import Pipe
from pathlib import Path

import numpy as np
import pytest

from experiments.synthetic_video import write_video
from policy_bridge.dataset import decode
from policy_bridge.dataset.build import BuildSettings
from policy_bridge.media.timeline import MediaError, StreamSpan


def settings(**fields) -> BuildSettings:
    return BuildSettings(**{"skip_seconds": 1.0, **fields})


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    """4 s at 30 fps with audio: after the 1 s skip, windows start every 0.25 s at 1.0-3.0 s."""
    return write_video(tmp_path_factory.mktemp("decode") / "v.mkv", 4.0, seed=3)


def hand_ticks() -> list[int]:
    """The floor sampling's ticks of the 9 windows at 1.0, 1.25, ..., 3.0 s, in order."""
    offsets = [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 31]
    return sorted({32 + 8 * k + o for k in range(9) for o in offsets})


def drained(messages: queue.Queue) -> list:
    out = []
    while not messages.empty():
        out.append(messages.get_nowait())
    return out


def test_a_worker_sends_the_prepared_video_its_frames_in_chunks_and_the_end(video):
    sent = queue.Queue()
    decode._work([(7, str(video))], settings(), sent, frame_chunk=20)
    messages = drained(sent)
    kinds = [kind for kind, _, _ in messages]
    ticks = hand_ticks()
    assert len(ticks) == 56  # 47 even ticks 32-124 and 9 odd ones: 56.
    assert kinds == ["prepared", "frames", "frames", "frames", "end"]
    assert {episode for _, episode, _ in messages} == {7}
    prepared = messages[0][2]
    np.testing.assert_allclose(prepared.starts, 1.0 + 0.25 * np.arange(9))
    assert prepared.ticks.tolist() == ticks
    chunks = [payload for kind, _, payload in messages if kind == "frames"]
    assert [len(t) for t, _ in chunks] == [20, 20, 16]
    assert np.concatenate([t for t, _ in chunks]).tolist() == ticks
    assert all(f.shape[1:] == (160, 256, 3) and f.dtype == np.uint8 for _, f in chunks)
    here = list(decode.video_frames(video, prepared, settings()))
    stacked = np.concatenate([f for _, f in chunks])
    np.testing.assert_array_equal(stacked, np.stack([f for _, f in here]))
    assert messages[-1][2] is None


def test_a_worker_of_exactly_whole_chunks_sends_no_empty_chunk(video):
    sent = queue.Queue()
    decode._work([(0, str(video))], settings(), sent, frame_chunk=14)
    frames = [p for kind, _, p in drained(sent) if kind == "frames"]
    assert [len(t) for t, _ in frames] == [14, 14, 14, 14]


def test_a_worker_skips_a_bad_video_and_goes_on_but_stops_at_a_failure(video, tmp_path):
    broken = tmp_path / "broken.mkv"
    broken.write_bytes(b"not a video")
    sent = queue.Queue()
    jobs = [(0, str(broken)), (1, str(video)), (2, str(video))]
    decode._work(jobs, settings(resize="cubic"), sent)  # resize fails once frames decode.
    messages = drained(sent)
    assert messages[0][:2] == ("skipped", 0)
    assert "unreadable or corrupt" in messages[0][2]
    assert [m[:2] for m in messages[1:]] == [("prepared", 1), ("failed", 1)]
    assert "ValueError: unknown resize 'cubic'" in messages[2][2]  # Video 2 is never begun.


def test_one_process_decodes_in_order_and_hands_a_skip_as_its_error(video, tmp_path):
    broken = tmp_path / "broken.mkv"
    broken.write_bytes(b"not a video")
    seen = []
    for episode, prepared, frames in decode.decoded_videos(
        [(5, broken), (3, video)], settings(), 0
    ):
        seen.append((episode, type(prepared).__name__, [tick for tick, _ in frames]))
    assert seen == [(5, "MediaError", []), (3, "PreparedVideo", hand_ticks())]


class FakeProcess:
    def __init__(self, log, number):
        self.log, self.number = log, number

    def is_alive(self):
        return True

    def terminate(self):
        self.log.append(("terminate", self.number))

    def join(self):
        self.log.append(("join", self.number))


def test_worker_k_decodes_every_kth_video_and_unread_frames_are_drained(video):
    log, started = [], {}

    def start_workers(jobs, chosen, count):
        started["count"] = count
        queues = []
        for number in range(count):  # Each worker's messages, made here in full.
            sent = queue.Queue()
            decode._work([(e, str(p)) for e, p in jobs[number::count]], chosen, sent)
            queues.append(sent)
        return queues, [FakeProcess(log, n) for n in range(count)]

    broken = video.parent / "broken.mkv"
    broken.write_bytes(b"not a video")
    jobs = [(10, video), (11, broken), (12, video)]
    seen = []
    for episode, prepared, frames in decode.decoded_videos(
        jobs, settings(), 5, start_workers, 0.01
    ):
        first = next(frames, None)  # The encoder reads one frame and leaves the rest.
        seen.append((episode, type(prepared).__name__, None if first is None else first[0]))
        if episode == 11:
            assert str(prepared).startswith("unreadable or corrupt audio (")
    assert started["count"] == 3  # No more workers than videos.
    assert seen == [(10, "PreparedVideo", 32), (11, "MediaError", None), (12, "PreparedVideo", 32)]
    assert sorted(log) == [("join", n) for n in range(3)] + [("terminate", n) for n in range(3)]


def test_start_workers_bounds_each_queue_and_deals_the_videos_round():
    made = []

    class Context:
        def Queue(self, maxsize):  # noqa: N802 (multiprocessing's name)
            made.append(("queue", maxsize))
            return f"queue {len(made)}"

        def Process(self, target, args, daemon):  # noqa: N802
            made.append(("process", target, args, daemon))
            return types.SimpleNamespace(start=lambda: made.append("start"))

    jobs = [(e, Path(f"/v/{e}.mkv")) for e in range(5)]
    queues, processes = decode.start_workers(jobs, "S", 2, Context())
    assert made[:2] == [("queue", decode.QUEUE_MESSAGES)] * 2
    assert decode.QUEUE_MESSAGES == 8
    first = [(0, "/v/0.mkv"), (2, "/v/2.mkv"), (4, "/v/4.mkv")]
    assert made[2] == ("process", decode._work, (first, "S", "queue 1"), True)
    second = [(1, "/v/1.mkv"), (3, "/v/3.mkv")]
    assert made[3] == ("process", decode._work, (second, "S", "queue 2"), True)
    assert made[4:] == ["start", "start"] and len(queues) == len(processes) == 2
    assert decode.START_METHOD == "spawn"  # A forked child of a process holding torch hangs.


def test_start_workers_starts_spawned_processes_by_default(video):
    queues, processes = decode.start_workers([(0, video)], settings(), 1)
    try:
        assert processes[0].daemon and type(processes[0]).__name__ == "SpawnProcess"
        messages = decode._Messages(queues[0], processes[0], 0, 0.05)
        assert messages.next()[0] == "prepared"
    finally:
        processes[0].terminate()
        processes[0].join()


def test_a_waiting_encoder_polls_a_live_worker_until_its_message_comes():
    class SlowQueue:
        def __init__(self):
            self.asked = []

        def get(self, timeout):
            self.asked.append(timeout)
            if len(self.asked) < 3:
                raise queue.Empty
            return ("end", 1, None)

    slow = SlowQueue()
    alive = types.SimpleNamespace(is_alive=lambda: True, exitcode=None)
    assert decode._Messages(slow, alive, 1).next() == ("end", None)
    assert slow.asked == [decode.WORKER_POLL_SECONDS] * 3
    assert decode.WORKER_POLL_SECONDS == 5.0


def test_a_worker_exits_once_the_process_that_started_it_is_gone():
    reader, writer = Pipe(duplex=False)
    exits = []
    parent = types.SimpleNamespace(sentinel=reader)
    watcher = threading.Thread(target=decode._exit_with_parent, args=(lambda: parent, exits.append))
    watcher.start()
    watcher.join(0.2)
    assert watcher.is_alive() and exits == []  # The parent lives: the worker waits.
    writer.close()
    watcher.join(5)
    assert not watcher.is_alive() and exits == [1]
    decode._exit_with_parent(lambda: None, exits.append)  # Not a worker: returns at once.
    assert exits == [1]
    decode._exit_with_parent()  # This process is no worker: its defaults return at once.


def test_why_a_video_gives_no_window(tmp_path):
    held_asked = []

    def tracks(audio, video, holes=()):
        """The readers of ``prepare_video`` for stand-in streams of these spans."""
        audio_track = types.SimpleNamespace(
            span=StreamSpan(*audio, holes), origin_s=0.0, waveform=np.zeros(4), record=dict
        )
        video_track = types.SimpleNamespace(span=StreamSpan(*video), origin_s=0.0, record=dict)
        return {
            "read_audio": lambda path, stream: audio_track,
            "read_video": lambda path, held: held_asked.append(held) or video_track,
        }

    readers = tracks((0.0, 2.5), (0.25, 1.75))
    with pytest.raises(MediaError) as raised:
        decode.prepare_video(tmp_path / "v.mkv", settings(), **readers)
    assert str(raised.value) == (
        "too short: audio and frames together cover 0.25-1.75 s, no 1 s window after the 1 s skip"
    )
    readers = tracks((0.0, 2.4), (0.0, 2.4), holes=((1.2, 1.3),))  # Windows at 1.0, 1.25 s.
    with pytest.raises(MediaError, match=r"^every window \(2\) overlaps a hole in a stream$"):
        decode.prepare_video(tmp_path / "v.mkv", settings(), **readers)
    readers = tracks((0.0, 2.4), (0.0, 2.4), holes=((2.1, 2.2),))
    audio_track = readers["read_audio"](None, 0)
    audio_track.origin_s = 1.23456789  # To the microsecond in the manifest.
    readers["read_video"](None, 0).origin_s = 0.5
    prepared = decode.prepare_video(
        tmp_path / "v.mkv", settings(audio_stream=1, held_frame_seconds=0.75), **readers
    )
    assert held_asked[-1] == 0.75  # The build's own threshold reaches the probe.
    assert prepared.starts.tolist() == [1.0]
    assert prepared.waveform is audio_track.waveform and prepared.video_origin_s == 0.5
    assert prepared.ticks.tolist() == [32 + o for o in (0, 2, 4, 6, 8, 10, 12, 14, 16, 18,
                                                         20, 22, 24, 26, 28, 31)]  # fmt: skip
    assert prepared.streams == {
        "clock_origin_s": 1.234568,
        "audio": {"stream": 1},
        "video": {},
        "windows_dropped": 1,
    }


def test_a_decode_worker_imports_neither_torch_nor_jax(video):
    """What a spawned worker runs, in a fresh interpreter: its modules, its settings' class
    and a whole video's decoding; the encoders' libraries are never loaded there."""
    from tests.conftest import run_python

    code = (
        "import json, queue, sys\n"
        "from policy_bridge.dataset import decode\n"
        "from policy_bridge.dataset.build import BuildSettings\n"
        "sent = queue.Queue()\n"
        "decode._work([(0, sys.argv[1])], BuildSettings(skip_seconds=1.0), sent)\n"
        "kinds = [sent.get_nowait()[0] for _ in range(sent.qsize())]\n"
        "loaded = sorted({'torch', 'transformers', 'jax'} & set(sys.modules))\n"
        "print(json.dumps({'loaded': loaded, 'last': kinds[-1]}))\n"
    )
    report, _ = run_python(code, str(video))
    assert report == {"loaded": [], "last": "end"}


def test_a_dead_worker_is_an_error_not_a_wait():
    log = []
    dead = types.SimpleNamespace(is_alive=lambda: False, exitcode=3)
    dead.terminate, dead.join = (lambda: log.append("terminate")), (lambda: log.append("join"))

    def start(jobs, chosen, count):
        return [queue.Queue()], [dead]

    with pytest.raises(RuntimeError, match=r"^decode worker stopped \(exit code 3\)$"):
        next(decode.decoded_videos([(0, Path("/v/0.mkv"))], settings(), 1, start, 0.01))
    assert log == ["terminate", "join"]


def test_the_poll_interval_asked_for_is_the_one_each_videos_wait_uses():
    asked = []

    class SkippingQueue:
        def get(self, timeout):
            asked.append(timeout)
            return ("skipped", 0, "too short")

    alive = types.SimpleNamespace(is_alive=lambda: True, terminate=lambda: None, join=lambda: None)

    def start(jobs, chosen, count):
        return [SkippingQueue()], [alive]

    videos = decode.decoded_videos([(0, Path("/v/0.mkv"))], settings(), 1, start, 0.25)
    ((episode, error, frames),) = list(videos)
    assert (episode, str(error), list(frames), asked) == (0, "too short", [], [0.25])
    assert isinstance(error, MediaError)


def test_a_worker_watches_its_parent_from_a_daemon_thread(video):
    watched = []

    def watch():
        watched.append(threading.current_thread().daemon)

    decode._work([], settings(), queue.Queue(), watch=watch)
    for _ in range(100):
        if watched:
            break
        threading.Event().wait(0.01)
    assert watched == [True]  # A daemon: it never keeps a finished worker alive.


def test_decode_workers_default_to_the_spare_cores_only_beside_a_gpu():
    from jaxclip.parallel.devices import usable_cores
    from policy_bridge.dataset.decode import default_decode_workers

    assert default_decode_workers("cuda", 16) == 15
    assert default_decode_workers(cores=16) == 15  # Asked with no device: beside a GPU.
    assert default_decode_workers("cuda:1", 16) == 15
    assert default_decode_workers("cpu", 16) == 0  # The CPU encoders use every core already.
    assert default_decode_workers("cuda", 1) == 0  # One core: the encoder's, none beside it.
    assert default_decode_workers("cuda") == max(usable_cores() - 1, 0)  # This host's cores.


def test_a_chunk_of_unequal_ticks_and_frames_is_an_error_not_a_short_video():
    from tests.test_mutation_pins import ListQueue

    alive = types.SimpleNamespace(is_alive=lambda: True, exitcode=None)
    uneven = (np.array([0, 2, 4]), np.zeros((2, 160, 256, 3), np.uint8))
    messages = decode._Messages(ListQueue([("frames", 1, uneven), ("end", 1, None)]), alive, 1)
    with pytest.raises(ValueError, match="zip"):
        list(messages.frames())
