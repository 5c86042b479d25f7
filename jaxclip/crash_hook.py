"""A test hook: kill the process with SIGKILL at a named point of a run.

Crash-consistency tests set ``STEVE_AUDIO_CRASH_AT=POINT:EPOCH`` on a child process, so the
kill lands exactly there rather than after a guessed delay. Unset, it does nothing.

Points: ``metrics-appended`` (the epoch's line is in metrics.jsonl, its checkpoint not yet
written), ``checkpoint-unrenamed`` (the checkpoint's temporary file is complete, not yet
renamed), ``checkpoint-renamed`` (the checkpoint is in place); for ``build-dataset``,
``shard-written:EPISODE`` (the video's shard file is in place, the manifest not yet updated).
"""

import os
import signal

CRASH_ENV = "STEVE_AUDIO_CRASH_AT"


def crash_point(name: str, epoch) -> None:
    if os.environ.get(CRASH_ENV) == f"{name}:{epoch}":
        os.kill(os.getpid(), signal.SIGKILL)
