"""Many runs of one shape trained as one compiled program over a leading trial axis.

Every trial is an ordinary run directory: it is opened, initialised, checkpointed, logged and
finished by the same code as a single run (``jaxclip.train.trainer``), so its ``run.json``,
``metrics.jsonl`` and checkpoints are those of the equivalent single run. Only the epoch is
shared: the trials' states are stacked, their hyperparameters are arrays with a leading trial
axis (never Python constants baked into the trace), and one jitted epoch advances them all,
``vmap``-ped over the trial axis.

On CPU devices the group's program may hold its trials side by side instead (the same
per-trial epoch, written once per trial, its hyperparameters still read from the arrays), or
train them in turn; ``jaxclip.train.cpu_layout`` says when, and why.

A trial advances only when it is at the group's previous epoch and below its own epoch count,
so a trial with fewer epochs keeps its state from its last epoch, and a resumed group whose
trials were checkpointed at different epochs lets the laggards catch up first. With more than
one device the trial axis is sharded over a 1-D mesh (``TRIAL_AXIS``), the data replicated; a
group uses at most one device per trial and is padded with never-active copies to a multiple of
its device count.
"""

import contextlib
import dataclasses
import functools
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from jaxclip.fileio import read_json
from jaxclip.progress import progress
from jaxclip.train.cpu_layout import in_turn_for, side_by_side_for
from jaxclip.train.kind import RunKind
from jaxclip.train.recipe import epoch_body
from jaxclip.train.run import fit_spec, run_record, validation_fingerprint
from jaxclip.train.rundir import LOSS_WORDS, RUN_FILE, checkpoint_path, divergence_of
from jaxclip.train.scalars import scalar_logs
from jaxclip.train.trainer import (
    BestEpoch,
    DivergedEpoch,
    FitSpec,
    book_epoch,
    finish_run,
    open_run,
)


@dataclasses.dataclass
class Trial:
    """One run of a group: its kind (whose ``hyper_of`` gives its traced hyperparameters, the
    same keys for every trial of a group), where it lives and what its single run would
    record (``jaxclip.train.run.fit_spec`` and ``run_record``), and its epoch count."""

    name: str
    kind: RunKind
    spec: FitSpec
    record: dict
    epochs: int
    diverged: bool = False


def make_trial(
    name: str,
    kind: RunKind,
    run_dir,
    train,
    val,
    *,
    epochs,
    checkpoint_every,
    train_fingerprint=None,
    val_fingerprint=None,
) -> Trial:
    """The trial that trains as the single run of ``kind`` in ``run_dir`` would (its
    ``run.json`` too: the fingerprints, when not given, are taken of ``train`` and ``val``)."""
    val_fingerprint = val_fingerprint or validation_fingerprint(val)
    record = run_record(kind, train, train_fingerprint, val_fingerprint)
    spec = fit_spec(
        kind, run_dir, record, train, val, epochs=epochs, checkpoint_every=checkpoint_every
    )
    return Trial(name=name, kind=kind, spec=spec, record=record, epochs=epochs)


def is_finished(trial: Trial) -> bool:
    """Whether the trial has nothing left to train: it finished its epochs, or it diverged
    (``run.json`` records where; training it again would only diverge again)."""
    run_file = trial.spec.run_dir / RUN_FILE
    if not run_file.is_file() or not checkpoint_path(trial.spec.run_dir).is_file():
        return False
    record = read_json(run_file)
    if not isinstance(record, dict):
        return False
    if divergence_of(record):
        return True
    return bool(record.get("finished")) and record.get("epochs") == trial.epochs


TRIAL_AXIS = "trials"


def group_epoch_fn(
    make_body: Callable[[dict], Callable], *, side_by_side: bool = False, mesh: Mesh | None = None
):
    """``(states, hyper, limits, epoch, data) -> (states, metrics)`` over stacked trials.

    ``make_body(hyper)`` returns the unjitted epoch of one trial whose hyperparameters are the
    traced scalars in ``hyper``. The trials are vmapped, or with ``side_by_side`` written out
    one by one (see the module's notes); both compute each trial's own epoch. ``mesh``: the
    devices the trial axis is sharded over. Vmapped, the inputs' shardings carry it (XLA
    partitions the batched program); side by side, each device writes out its own trials.
    """

    def one_trial(state, hyper, limit, epoch, data):
        new_state, metrics = make_body(hyper)(state, data)
        active = (state["epoch"] == epoch - 1) & (epoch <= limit)
        new_state = jax.tree.map(lambda new, old: jnp.where(active, new, old), new_state, state)
        return new_state, metrics

    def vmapped(states, hyper, limits, epoch, data):
        return jax.vmap(one_trial, in_axes=(0, 0, 0, None, None))(
            states, hyper, limits, epoch, data
        )

    def trial_by_trial(states, hyper, limits, epoch, data):
        lanes = range(limits.shape[0])
        return stack_trials(
            [one_trial(_lane(states, i), _lane(hyper, i), limits[i], epoch, data) for i in lanes]
        )

    if not side_by_side:
        return vmapped
    if mesh is None or mesh.size == 1:
        return trial_by_trial
    by_trial, everywhere = PartitionSpec(TRIAL_AXIS), PartitionSpec()
    # Each device's trials never meet another device's, so the body holds no collective and
    # the varying-across-devices check has nothing to verify.
    return jax.shard_map(
        trial_by_trial,
        mesh=mesh,
        in_specs=(by_trial, by_trial, by_trial, everywhere, everywhere),
        out_specs=(by_trial, by_trial),
        check_vma=False,
    )


def group_devices(devices, trials: int) -> list:
    """The devices a group of ``trials`` uses: one per trial at most, since a padded lane costs
    a whole trial's work."""
    return list(devices)[: max(1, min(len(devices), trials))]


def _lane(tree, index: int):
    return jax.tree.map(lambda leaf: leaf[index], tree)


def lane_splitter(count: int):
    """One compiled program that cuts a stacked tree into its first ``count`` lanes. The host
    needs every trial's state each epoch (its record, its best, its checkpoint); indexing the
    stacked arrays leaf by leaf costs a dispatch per leaf and trial, a tenth of a second a
    trial on a CPU, where this is one call for the group."""
    return jax.jit(lambda tree: [_lane(tree, index) for index in range(count)])


def stack_trials(trees):
    """Trees of equal structure stacked on a new leading trial axis."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


def trial_mesh(devices) -> Mesh | None:
    """The 1-D mesh over ``devices`` that the trial axis is sharded over; None for one device."""
    return Mesh(np.array(devices), (TRIAL_AXIS,)) if len(devices) > 1 else None


def hyper_arrays(kinds: list[RunKind]) -> dict:
    """The kinds' traced hyperparameters, stacked on a leading trial axis."""
    values = [kind.hyper_of() for kind in kinds]
    return {key: jnp.asarray([value[key] for value in values]) for key in values[0]}


def place_group(states, hyper, limits, data, mesh: Mesh | None):
    """The group's inputs on its devices: trial-stacked trees split over ``mesh``'s trial axis,
    the data replicated."""
    if mesh is None:
        return jax.device_put((states, hyper, limits, data))
    by_trial, replicated = (
        NamedSharding(mesh, PartitionSpec(TRIAL_AXIS)),
        NamedSharding(mesh, PartitionSpec()),
    )
    return (
        jax.device_put(states, by_trial),
        jax.device_put(hyper, by_trial),
        jax.device_put(limits, by_trial),
        jax.device_put(data, replicated),
    )


class _AtOnce:
    """A group's trials stacked on a trial axis: one program advances them all an epoch."""

    def __init__(self, make_body, states, todo, data, devices):
        self.devices = devices
        mesh = trial_mesh(devices)
        self.replicated = devices[0] if mesh is None else NamedSharding(mesh, PartitionSpec())
        padding = -len(todo) % len(devices)
        lanes = todo + [todo[0]] * padding  # Padded lanes never advance: their limit is 0.
        limits = jnp.asarray([t.epochs for t in todo] + [0] * padding, jnp.int32)
        self.stacked, self.hyper, self.limits, self.data = place_group(
            stack_trials(states + [states[0]] * padding),
            hyper_arrays([t.kind for t in lanes]),
            limits,
            data,
            mesh,
        )
        side_by_side = side_by_side_for(devices, len(todo))
        self.layout = "side by side" if side_by_side else "vmapped"
        body = group_epoch_fn(make_body, side_by_side=side_by_side, mesh=mesh)
        started = time.perf_counter()
        self.compiled = (
            jax.jit(body, donate_argnums=0)
            .lower(self.stacked, self.hyper, self.limits, jnp.int32(1), self.data)
            .compile()
        )
        self.compile_seconds = time.perf_counter() - started
        self.split = lane_splitter(len(todo))

    def advance(self, epoch: int, active: list[bool]):
        """(the epoch's metrics on the host by trial, each trial's state after it); the
        inactive trials' lanes compute and keep their state. Every copy between host and
        devices here is explicit: the epoch number in, the metrics out."""
        del active
        epoch = jax.device_put(np.int32(epoch), self.replicated)
        self.stacked, metrics = self.compiled(
            self.stacked, self.hyper, self.limits, epoch, self.data
        )
        return jax.device_get(metrics), self.split(self.stacked)


class _InTurn:
    """A group's trials one after another each epoch, all through one trial's compiled epoch:
    the program of a single run, compiled once for the group."""

    layout = "in turn"

    def __init__(self, make_body, states, todo, data, device):
        self.devices = [device]
        self.data = jax.device_put(data, device)
        self.lanes = [
            jax.device_put(
                (stack_trials([state]), hyper_arrays([trial.kind]), jnp.asarray([trial.epochs])),
                device,
            )
            for state, trial in zip(states, todo, strict=True)
        ]
        body = group_epoch_fn(make_body, side_by_side=True)
        stacked, hyper, limits = self.lanes[0]
        started = time.perf_counter()
        self.compiled = (
            jax.jit(body, donate_argnums=0)
            .lower(stacked, hyper, limits, jnp.int32(1), self.data)
            .compile()
        )
        self.compile_seconds = time.perf_counter() - started
        self.split = lane_splitter(1)

    def advance(self, epoch: int, active: list[bool]):
        """As ``_AtOnce.advance``; an inactive trial (finished, diverged or behind) is not run."""
        epoch = jax.device_put(np.int32(epoch), self.devices[0])
        metrics = {}
        for index, (stacked, hyper, limits) in enumerate(self.lanes):
            if not active[index]:
                continue
            stacked, trial_metrics = self.compiled(stacked, hyper, limits, epoch, self.data)
            self.lanes[index] = (stacked, hyper, limits)
            metrics[index] = jax.device_get(trial_metrics)
        keys = next(iter(metrics.values()), {})
        host = {key: [metrics[i][key][0] if i in metrics else None for i in range(len(active))]
                for key in keys}  # fmt: skip
        return host, [self.split(stacked)[0] for stacked, _, _ in self.lanes]


def train_trials(
    trials: list[Trial],
    train_data: dict,
    *,
    resume: bool,
    label: str,
    devices=None,
    on_epoch_end=None,
) -> list[Trial]:
    """Trains one group (trials of one kind, of equal shapes and batch size) to each trial's
    epochs, with the epoch of their kind (``jaxclip.train.recipe.epoch_body``).

    One trial's training step's work (``RunKind.step_flops``) picks the layout on a CPU (see
    ``in_turn_for``). Each trained epoch runs under ``transfer_guard("disallow")``, as a
    single run's does, and is booked per trial by the single run's ``book_epoch``. Finished
    and diverged trials are left alone on resume. Returns the trials that trained here.
    """
    todo = [t for t in trials if not (resume and is_finished(t))]
    if not todo:
        return []
    devices = group_devices(devices or jax.local_devices(), len(todo))
    kind = todo[0].kind
    make_body = functools.partial(epoch_body, kind)
    in_turn = in_turn_for(devices, kind.step_flops())
    with contextlib.ExitStack() as stack:
        opened = [
            stack.enter_context(
                open_run(
                    t.spec.run_dir,
                    t.record,
                    t.kind.init_state,
                    resume=resume and (t.spec.run_dir / RUN_FILE).is_file(),
                    epochs=t.epochs,
                )
            )
            for t in todo
        ]
        states = [state for state, _, _ in opened]
        bests = [BestEpoch(best) for _, _, best in opened]
        scores = [math.inf] * len(todo)  # Each trial's lowest validation (or training) loss.
        done = [int(state["epoch"]) for state in states]
        stack.enter_context(scalar_logs((t.spec, d + 1) for t, d in zip(todo, done, strict=True)))
        data = {"audio": train_data["audio"], "video": train_data["video"]}
        if in_turn:
            group = _InTurn(make_body, states, todo, data, devices[0])
        else:
            group = _AtOnce(make_body, states, todo, data, devices)
        print(
            f"{label}: compiled one epoch of {_count(todo, 'trial')} ({group.layout} on "
            f"{_count(group.devices, group.devices[0].platform + ' device')}) in "
            f"{group.compile_seconds:.1f} s",
            file=sys.stderr,
        )
        first, last = min(done), max(t.epochs for t in todo)
        bar = progress(total=last, initial=first, desc=label, unit="epoch", file=sys.stderr)
        try:
            for epoch in range(first + 1, last + 1):
                active = [
                    not trial.diverged and done[lane] == epoch - 1 and epoch <= trial.epochs
                    for lane, trial in enumerate(todo)
                ]
                started = time.perf_counter()
                # Any hidden host<->device copy inside the epoch would be a bug: make it raise.
                with jax.transfer_guard("disallow"):
                    host, lane_states = group.advance(epoch, active)
                seconds = time.perf_counter() - started
                for lane, trial in enumerate(todo):
                    if not active[lane]:
                        continue
                    train = {key: float(np.mean(value[lane])) for key, value in host.items()}
                    try:
                        record = book_epoch(
                            trial.spec, epoch, train, lane_states[lane], seconds, bests[lane]
                        )
                    except DivergedEpoch as stop:
                        trial.diverged = True
                        tqdm.write(
                            f"warning: {trial.name}: {LOSS_WORDS[stop.metric]} is {stop.value} "
                            f"at epoch {epoch}; the trial stops, its last good checkpoint is kept",
                            file=sys.stderr,
                        )
                        continue
                    scores[lane] = min(scores[lane], record.get("val_loss", record["train_loss"]))
                    done[lane] = epoch
                    if epoch == trial.epochs:
                        finish_run(trial.spec.run_dir, trial.record, trial.epochs)
                bar.set_postfix(_best_so_far(todo, scores), refresh=False)
                bar.update(1)
                if on_epoch_end:
                    on_epoch_end(epoch)
        finally:
            bar.close()
    return todo


def _count(items, noun: str) -> str:
    return f"{len(items)} {noun}{'s' if len(items) > 1 else ''}"


def _best_so_far(trials: list[Trial], scores: list[float]) -> dict:
    value, name = min(zip(scores, (t.name for t in trials), strict=True))
    return {"best": f"{name} {value:.4f}"} if math.isfinite(value) else {}


def trial_dir(sweep_dir, name: str) -> Path:
    return Path(sweep_dir) / "trials" / name
