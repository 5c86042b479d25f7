"""The host loop: one for every way of training, a single run and a sweep's group alike.

A ``Runner`` (``jaxclip.train.runners``) does whole epochs on the devices for one or more
lanes; this loop compiles it, advances it epoch by epoch under the transfer guard, hands each
lane's epoch to its ``RunDir`` (``jaxclip.train.rundir``), handles divergence and draws the
progress bar on stderr. No math and no file layout live here.
"""

import dataclasses
import math
import sys
import time
from collections.abc import Callable

import jax
import numpy as np
from tqdm import tqdm

from jaxclip.errors import TrainingDivergedError
from jaxclip.parallel.distributed import (
    host_copy,
    is_main_process,
    is_multi_process,
    main_process_word,
)
from jaxclip.progress import progress
from jaxclip.train.rundir import LOSS_WORDS, DivergedEpoch, RunDir, checkpoint_path
from jaxclip.train.runners import Runner


class Lane:
    """One run the loop drives: its open ``RunDir``, its name in messages, and where it is."""

    def __init__(self, name: str, run: RunDir, done: int):
        self.name, self.run, self.done = name, run, done
        self.score = math.inf  # Its lowest validation (or training) loss so far.
        self.last: dict = {}  # Its last epoch's metrics line (none where this process books none).
        self.stopped = False  # Stopped early by the loop's judge (a sweep's pruner).

    def is_active(self, epoch: int) -> bool:
        """Whether it trains ``epoch``: it is at the epoch before (a diverged lane stays behind
        its epoch for good), it has that many and it was not stopped early."""
        return not self.stopped and self.done == epoch - 1 and epoch <= self.run.spec.epochs


@dataclasses.dataclass(frozen=True)
class Processes:
    """This process among the run's: whether it is process 0, which alone books and validates,
    and whether there are others, which ``told`` tells process 0's word (a collective)."""

    main: bool
    several: bool
    told: Callable[[str | None, str], str | None] = main_process_word


def this_process() -> Processes:
    return Processes(is_main_process(), is_multi_process())


def train_lanes(
    runner: Runner,
    lanes: list[Lane],
    *,
    label: str,
    trials: bool = False,
    on_epoch_end=None,
    judge: Callable[[str, int, dict], str | None] | None = None,
    processes: Processes | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> None:
    """Trains every lane from its epoch to its own epoch count.

    Each lane that reaches its epochs is finished. A lane whose loss is not finite writes
    nothing of that epoch (its last good checkpoint stays): with ``trials`` (a sweep's group)
    it warns and drops out while the others go on, else the run stops with
    TrainingDivergedError. ``on_epoch_end(epoch)`` runs after each epoch's bookkeeping (a
    test's interruption). ``judge(name, epoch, line)``, asked after each lane's good epoch
    short of its last, returns why the lane should stop there (a sweep's pruner), or None: a
    stopped lane's run directory records it (``RunDir.stop``) and the runner retires it.
    ``processes``: this one among the run's (``this_process()`` by default); ``clock``: the
    seconds that time the compile and each epoch.
    """
    processes = processes or this_process()
    started = clock()
    runner.compile()
    if processes.main:
        seconds = clock() - started
        print(f"{label}: compiled {runner.compiled_what} in {seconds:.1f} s", file=sys.stderr)
    first = min(lane.done for lane in lanes)
    last = max(lane.run.spec.epochs for lane in lanes)
    bar = progress(
        total=last,
        initial=first,
        desc=label,
        unit="epoch",
        file=sys.stderr,
        dynamic_ncols=True,
        disable=not processes.main,
    )
    try:
        for index, lane in enumerate(lanes):
            if lane.done == lane.run.spec.epochs:  # Trained before, not yet marked finished.
                runner.retire(index)
                if processes.main:
                    lane.run.finish()
        for epoch in range(first + 1, last + 1):
            active = [lane.is_active(epoch) for lane in lanes]
            if not any(active):  # Every lane finished, diverged or stopped: none comes back.
                break
            started = clock()
            with jax.transfer_guard(runner.transfers):
                metrics, states = runner.advance(epoch, active)
            seconds = clock() - started
            for index, lane in enumerate(lanes):
                if active[index]:
                    means = {key: float(np.mean(value)) for key, value in metrics[index].items()}
                    _book(lane, epoch, means, states[index], seconds, trials, processes)
                    if judge and lane.done == epoch < lane.run.spec.epochs:
                        _judge(judge, lane, epoch, states[index], processes)
                    if not lane.is_active(epoch + 1):
                        runner.retire(index)
            bar.set_postfix(_postfix(lanes, trials), refresh=False)
            bar.update(1)
            if on_epoch_end:
                on_epoch_end(epoch)
    finally:
        bar.close()


def _book(lane: Lane, epoch, train: dict, state: dict, seconds: float, trials, processes):
    """One lane's trained epoch: booked in its run directory (by process 0), its divergence
    handled."""
    run, stop = lane.run, None
    if processes.main:
        # With several processes the bookkeeping reads process 0's own replica, so
        # validation and checkpoints involve no other process.
        try:
            lane.last = run.record_epoch(
                epoch, train, host_copy(state) if processes.several else state, seconds
            )
        except DivergedEpoch as diverged:
            stop = diverged
    elif not math.isfinite(train["loss"]):
        stop = DivergedEpoch(epoch, "train_loss", train["loss"])
    said = str(stop) if stop else None
    if processes.several and run.spec.evaluate is not None:
        # Only process 0 validates: the others learn from it whether to stop.
        said = processes.told(said, f"epoch {epoch}: validation diverged")
    if said is None:
        lane.done = epoch
        if lane.last:
            lane.score = min(lane.score, lane.last.get("val_loss", lane.last["train_loss"]))
        if lane.done == run.spec.epochs and processes.main:
            run.finish()
        return
    if not trials:
        raise TrainingDivergedError(
            f"{said}; stopped, the last good checkpoint {checkpoint_path(run.path)} "
            f"(epoch {run.saved_epoch}) is kept"
        )
    tqdm.write(
        f"warning: {lane.name}: {LOSS_WORDS[stop.metric]} is {stop.value} at epoch {epoch}; "
        "the trial stops, its last good checkpoint is kept",
        file=sys.stderr,
    )


def _judge(judge, lane: Lane, epoch: int, state: dict, processes: Processes) -> None:
    """Asks process 0's judge whether ``lane`` stops after ``epoch``; every process hears."""
    why = judge(lane.name, epoch, lane.last) if processes.main else None
    if processes.several:
        why = processes.told(why, f"epoch {epoch}: stopped early")
    if why is None:
        return
    lane.stopped = True
    if processes.main:
        lane.run.stop(epoch, state, why)
    tqdm.write(f"{lane.name}: stopped after epoch {epoch}: {why}", file=sys.stderr)


def _postfix(lanes: list[Lane], trials: bool) -> dict:
    """A single run shows its last epoch's metrics; a group, its best trial so far."""
    if trials:
        score, name = min((lane.score, lane.name) for lane in lanes)
        return {"best": f"{name} {score:.4f}"} if math.isfinite(score) else {}
    record = lanes[0].last
    if not record:
        return {}
    shown = {"loss": f"{record['train_loss']:.4f}", "samples/s": f"{record['samples_per_s']:.0f}"}
    for key in (lanes[0].run.spec.select_best, "val_a2v_r1"):
        if key and key in record:
            shown[key] = f"{record[key]:.4f}"
    return shown
