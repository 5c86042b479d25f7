"""Decoding a video for the builder: its audio, its windows and the frames they use, in this
process or in worker processes beside the encoding.

``decoded_videos`` yields the pending videos in order, each with a stream of its (tick, frame)
pairs. With workers, video k is decoded by worker k mod N, which sends it in messages of
``FRAME_CHUNK`` frames through a queue of at most ``QUEUE_MESSAGES``: a worker runs ahead of
the encoder by at most that many messages (``QUEUE_MESSAGES * FRAME_CHUNK`` frames of
160x256x3 bytes, about 63 MB, and the audio of the video it is on), then waits. The rows are
the same whoever decodes: the same functions run on the same file, and the frames reach the
encoder in the same order.
"""

import dataclasses
import multiprocessing
import multiprocessing.connection
import os
import queue as queue_module
import threading
import traceback
from pathlib import Path

import numpy as np

from policy_bridge.media.audio_io import decode_audio
from policy_bridge.media.timeline import MediaError
from policy_bridge.media.video import probe_video, timeline_frames
from policy_bridge.media.windows import WINDOW_SECONDS, needed_ticks, paired_window_starts

FRAME_CHUNK = 64
QUEUE_MESSAGES = 8
WORKER_POLL_SECONDS = 5.0  # How often a waiting encoder checks that its worker still lives.


@dataclasses.dataclass
class PreparedVideo:
    """What a video gives before its frames are decoded: its 16 kHz audio, the windows'
    starts (seconds from the video stream's origin), the frames they need and the manifest's
    record of the streams. Plain arrays, so a decode worker can send it."""

    waveform: np.ndarray
    starts: np.ndarray
    ticks: np.ndarray  # needed_ticks(starts, sampling): the frames to decode, in order.
    video_origin_s: float
    streams: dict


def prepare_video(
    path: Path, settings, read_audio=decode_audio, read_video=probe_video
) -> PreparedVideo:
    """Reads both streams on the container's clock and picks the windows: those in the span
    where both have data, dropping (and counting) any that overlaps a hole of either stream.
    MediaError when no window is left. ``read_audio(path, stream)`` and ``read_video(path,
    held_frame_seconds)`` read the streams (``decode_audio``, ``probe_video``)."""
    audio = read_audio(path, settings.audio_stream)
    video = read_video(path, settings.held_frame_seconds)
    starts, dropped = paired_window_starts(
        (audio.span, video.span), settings.skip_seconds, settings.overlap
    )
    streams = {
        "clock_origin_s": round(audio.origin_s, 6),
        "audio": {"stream": settings.audio_stream, **audio.record()},
        "video": video.record(),
        "windows_dropped": int(dropped.size),
    }
    if starts.size == 0:
        begin = max(audio.span.start_s, video.span.start_s)
        end = min(audio.span.end_s, video.span.end_s)
        reason = (
            f"too short: audio and frames together cover {begin:.2f}-{end:.2f} s, no "
            f"{WINDOW_SECONDS:g} s window after the {settings.skip_seconds:g} s skip"
        )
        if dropped.size:
            reason = f"every window ({dropped.size}) overlaps a hole in a stream"
        raise MediaError(reason)
    ticks = needed_ticks(starts, settings.frame_sampling)
    return PreparedVideo(audio.waveform, starts, ticks, video.origin_s, streams)


def video_frames(path: Path, prepared: PreparedVideo, settings):
    """(tick, frame) for every frame ``prepared``'s windows use, decoded in order."""
    return timeline_frames(
        path, prepared.ticks.tolist(), origin_s=prepared.video_origin_s, resize=settings.resize
    )


def default_decode_workers(device: str = "cuda", cores: int | None = None) -> int:
    """With the encoders on a GPU, one decoding process per usable core (``cores``, by
    default this host's) but the encoder's. On a CPU, none: torch's encoders already keep
    every core busy, and a decoder beside them only takes cores from them (``bench dataset``
    measures both)."""
    if not str(device).startswith("cuda"):
        return 0
    if cores is None:
        from jaxclip.parallel.devices import usable_cores

        cores = usable_cores()
    return max(cores - 1, 0)


def decoded_videos(
    jobs, settings, workers: int, start=None, poll_seconds: float = WORKER_POLL_SECONDS
):
    """Yields ``(episode, prepared, frames)`` for ``jobs`` (episode, path) in order;
    ``prepared`` is a PreparedVideo or the MediaError that skips the video, ``frames`` its
    (tick, frame) pairs (which may raise MediaError too). Each ``frames`` must be read to its
    end, or left, before the next video is asked for. ``start``: what starts the workers
    (``start_workers``); ``poll_seconds``: how often a waiting encoder checks that its worker
    still lives."""
    if workers == 0:
        for episode, path in jobs:
            try:
                prepared = prepare_video(path, settings)
            except MediaError as error:
                yield episode, error, iter(())
                continue
            yield episode, prepared, video_frames(path, prepared, settings)
        return
    yield from _from_workers(jobs, settings, workers, start or start_workers, poll_seconds)


START_METHOD = "spawn"  # No fork of a process holding torch's threads: a forked child hangs.


def start_workers(jobs, settings, count: int, context=None):
    """(queues, processes) of ``count`` started decode workers, worker k taking every k-th of
    ``jobs`` (episode, path) and sending its messages through the k-th queue. ``context``:
    multiprocessing's, by ``START_METHOD``."""
    context = context or multiprocessing.get_context(START_METHOD)
    queues = [context.Queue(maxsize=QUEUE_MESSAGES) for _ in range(count)]
    processes = [
        context.Process(
            target=_work,
            args=([(e, str(p)) for e, p in jobs[number::count]], settings, queues[number]),
            daemon=True,
        )
        for number in range(count)
    ]
    for process in processes:
        process.start()
    return queues, processes


def _from_workers(jobs, settings, workers: int, start, poll_seconds: float):
    count = min(workers, len(jobs))
    queues, processes = start(jobs, settings, count)
    try:
        for index, (episode, _) in enumerate(jobs):
            worker = index % count
            messages = _Messages(queues[worker], processes[worker], episode, poll_seconds)
            kind, payload = messages.next()
            if kind == "skipped":
                yield episode, MediaError(payload), iter(())
                continue
            frames = messages.frames()
            yield episode, payload, frames
            for _ in frames:  # What the encoder left unread, up to the video's end.
                pass
    finally:
        for process in processes:
            process.terminate()
            process.join()


@dataclasses.dataclass
class _Messages:
    """One video's messages from its worker."""

    queue: object
    process: object
    episode: int
    poll_seconds: float = WORKER_POLL_SECONDS

    def next(self):
        while True:
            try:
                kind, episode, payload = self.queue.get(timeout=self.poll_seconds)
            except queue_module.Empty:
                if not self.process.is_alive():
                    raise RuntimeError(
                        f"decode worker stopped (exit code {self.process.exitcode})"
                    ) from None
                continue
            if episode != self.episode:
                raise RuntimeError(f"decode worker sent episode {episode}, not {self.episode}")
            if kind == "failed":
                raise RuntimeError(f"decode worker failed on episode {episode}:\n{payload}")
            return kind, payload

    def frames(self):
        while True:
            kind, payload = self.next()
            if kind == "end":
                return
            if kind == "skipped":
                raise MediaError(payload)
            ticks, frames = payload
            yield from zip(ticks.tolist(), frames, strict=True)


def _exit_with_parent(parent_process=multiprocessing.parent_process, exit=os._exit) -> None:
    """Ends this worker once the process that started it is gone, however it died (a kill -9,
    the OOM killer): a worker blocked on its full queue would otherwise wait forever."""
    parent = parent_process()
    if parent is not None:
        multiprocessing.connection.wait([parent.sentinel])
        exit(1)  # Not sys.exit: the queue's feeder thread may be blocked on a full pipe.


def _work(jobs, settings, queue, frame_chunk: int = FRAME_CHUNK, watch=_exit_with_parent) -> None:
    """A worker: decodes its videos one after another and sends each in order, its frames in
    chunks of ``frame_chunk``; ``watch`` runs on a daemon thread (it ends an orphaned worker)."""
    threading.Thread(target=watch, daemon=True).start()
    for episode, path in jobs:
        path = Path(path)
        try:
            prepared = prepare_video(path, settings)
            queue.put(("prepared", episode, prepared))
            ticks, frames = [], []
            for tick, frame in video_frames(path, prepared, settings):
                ticks.append(tick)
                frames.append(frame)
                if len(frames) == frame_chunk:
                    queue.put(("frames", episode, (np.asarray(ticks), np.stack(frames))))
                    ticks, frames = [], []
            if frames:
                queue.put(("frames", episode, (np.asarray(ticks), np.stack(frames))))
            queue.put(("end", episode, None))
        except MediaError as error:
            queue.put(("skipped", episode, str(error)))
        except Exception:  # Sent to the encoder, which stops the build with it.
            queue.put(("failed", episode, traceback.format_exc()))
            return
