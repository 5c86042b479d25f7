"""Many runs of one shape trained as one compiled program over a leading trial axis.

Every trial is an ordinary run directory (``jaxclip.train.rundir.RunDir``), driven by the
host loop of a single run (``jaxclip.train.trainer``), so its ``run.json``, ``metrics.jsonl``
and checkpoints are those of the equivalent single run. Only the epoch is shared: the group's
runner (``AtOnce`` or ``InTurn``, each a ``jaxclip.train.runners.Runner``) stacks the trials'
states, takes their hyperparameters as arrays with a leading trial axis (never Python
constants baked into the trace), and advances them all with one jitted epoch, ``vmap``-ped
over the trial axis.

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
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxclip.fileio import read_json
from jaxclip.train.cpu_layout import in_turn_for, side_by_side_for
from jaxclip.train.epoch import epoch_body
from jaxclip.train.kind import RunKind
from jaxclip.train.run import fit_spec, run_record, validation_fingerprint
from jaxclip.train.rundir import RUN_FILE, RunDir, checkpoint_path, divergence_of, stop_of
from jaxclip.train.trainer import Lane, train_lanes


@dataclasses.dataclass
class Trial:
    """One run of a group: its kind (whose ``hyper_of`` gives its traced hyperparameters, the
    same keys for every trial of a group) and its run directory, which records what its
    single run would (``jaxclip.train.run.fit_spec`` and ``run_record``)."""

    name: str
    kind: RunKind
    run: RunDir

    @property
    def epochs(self) -> int:
        return self.run.spec.epochs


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
    tensorboard_dir=None,
) -> Trial:
    """The trial that trains as the single run of ``kind`` in ``run_dir`` would (its
    ``run.json`` too: the fingerprints, when not given, are taken of ``train`` and ``val``)."""
    val_fingerprint = val_fingerprint or validation_fingerprint(val)
    record = run_record(kind, train, train_fingerprint, val_fingerprint)
    spec = fit_spec(
        kind,
        run_dir,
        record,
        train,
        val,
        epochs=epochs,
        checkpoint_every=checkpoint_every,
        tensorboard_dir=tensorboard_dir,
    )
    return Trial(name=name, kind=kind, run=RunDir(spec, record))


def is_finished(trial: Trial) -> bool:
    """Whether the trial has nothing left to train: it finished its epochs, it diverged
    (``run.json`` records where; training it again would only diverge again) or it was
    stopped early (its pruner's verdict stands)."""
    run_file = trial.run.path / RUN_FILE
    if not run_file.is_file() or not checkpoint_path(trial.run.path).is_file():
        return False
    record = read_json(run_file)
    if not isinstance(record, dict):
        return False
    if divergence_of(record) or stop_of(record):
        return True
    return bool(record.get("finished")) and record.get("epochs") == trial.epochs


TRIAL_AXIS = "trials"


def group_epoch_fn(
    make_body: Callable[[dict], Callable], *, side_by_side: bool, mesh: Mesh | None = None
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


def lane_padding(trials: int, devices: int) -> int:
    """The never-active lanes that make ``trials`` a whole number of lanes per device."""
    return -trials % devices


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


def host_stack(trees):
    """Trees of equal structure stacked on a new leading trial axis in host memory."""
    return jax.tree.map(lambda *leaves: np.stack(leaves), *jax.device_get(trees))


def hyper_arrays(kinds: list[RunKind]) -> dict:
    """The kinds' traced hyperparameters, stacked on a leading trial axis in host memory, in
    the types JAX gives Python numbers (float32, int32), for ``place_group`` to place."""
    values = [kind.hyper_of() for kind in kinds]
    stacked = {key: np.asarray([value[key] for value in values]) for key in values[0]}
    return {key: a.astype(jax.dtypes.canonicalize_dtype(a.dtype)) for key, a in stacked.items()}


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


def _count(items, noun: str) -> str:
    return f"{len(items)} {noun}{'s' if len(items) > 1 else ''}"


class GroupRunner:
    """What the two layouts of a group share: the compile line and the one-trial splitter."""

    transfers = "disallow"

    def compile(self) -> None:
        self.compiled = (
            jax.jit(self.body, donate_argnums=0)
            .lower(*self.example, np.int32(1), self.data)
            .compile()
        )

    @property
    def compiled_what(self) -> str:
        devices = _count(self.devices, self.devices[0].platform + " device")
        return f"one epoch of {_count(self.trials, 'trial')} ({self.layout} on {devices})"


class AtOnce(GroupRunner):
    """A group's trials stacked on a trial axis: one program advances them all an epoch.

    A retired trial (finished, diverged, stopped early) would still compute in its lane, its
    result thrown away; so once at most half of the program's lanes go on, the group is formed
    again from them before the next epoch, and the smaller program compiled: pruning saves the
    products, and a group of n trials compiles at most log2(n) times more.
    """

    def __init__(self, make_body, states, trials, data, devices):
        self.make_body, self.devices, self.trials = make_body, devices, trials
        self.mesh = trial_mesh(devices)
        self.replicated = (
            devices[0] if self.mesh is None else NamedSharding(self.mesh, PartitionSpec())
        )
        self.states, self.retired = list(states), set()
        self.data = place_group(None, None, None, data, self.mesh)[3]
        self._form(list(range(len(trials))))

    def _form(self, members: list[int]) -> None:
        """The group's program and inputs for the lanes ``members`` at their latest states."""
        self.members = members
        padding = lane_padding(len(members), len(self.devices))
        lanes = members + [members[0]] * padding  # Padded lanes never advance: their limit is 0.
        limits = np.asarray([self.trials[i].epochs for i in members] + [0] * padding, np.int32)
        states = [self.states[i] for i in lanes]
        # Lanes split over a mesh live on different devices: they are stacked on the host.
        stacked = stack_trials(states) if self.mesh is None else host_stack(states)
        self.stacked, self.hyper, self.limits, _ = place_group(
            stacked, hyper_arrays([self.trials[i].kind for i in lanes]), limits, None, self.mesh
        )
        side_by_side = side_by_side_for(self.devices, len(members))
        self.layout = "side by side" if side_by_side else "vmapped"
        self.body = group_epoch_fn(self.make_body, side_by_side=side_by_side, mesh=self.mesh)
        self.example = (self.stacked, self.hyper, self.limits)
        self.split = lane_splitter(len(members))

    def retire(self, lane: int) -> None:
        self.retired.add(lane)

    def advance(self, epoch: int, active: list[bool]):
        """Every lane of the program computes; an inactive one keeps its state (its limit or
        its epoch). Retired lanes leave the program first."""
        going_on = [i for i in self.members if i not in self.retired]
        if going_on and len(going_on) <= len(self.members) // 2:
            self._form(going_on)  # Smaller each time: never a size compiled before.
            self.compile()
        epoch = jax.device_put(np.int32(epoch), self.replicated)
        self.stacked, metrics = self.compiled(
            self.stacked, self.hyper, self.limits, epoch, self.data
        )
        host = jax.device_get(metrics)
        by_lane = [None] * len(self.trials)
        for position, (lane, state) in enumerate(
            zip(self.members, self.split(self.stacked), strict=True)
        ):
            by_lane[lane] = {key: value[position] for key, value in host.items()}
            self.states[lane] = state
        del active
        return by_lane, list(self.states)


class InTurn(GroupRunner):
    """A group's trials one after another each epoch, all through one trial's compiled epoch:
    the program of a single run, compiled once for the group."""

    layout = "in turn"

    def __init__(self, make_body, states, trials, data, device):
        self.devices, self.trials = [device], trials
        self.data = jax.device_put(data, device)
        self.lanes = [
            jax.device_put(
                (stack_trials([state]), hyper_arrays([trial.kind]), jnp.asarray([trial.epochs])),
                device,
            )
            for state, trial in zip(states, trials, strict=True)
        ]
        self.body = group_epoch_fn(make_body, side_by_side=True)
        self.example = self.lanes[0]
        self.split = lane_splitter(1)

    def retire(self, lane: int) -> None:
        del lane  # Never active again, it is never run again.

    def advance(self, epoch: int, active: list[bool]):
        """An inactive trial (finished, diverged, stopped or behind) is not run."""
        epoch = jax.device_put(np.int32(epoch), self.devices[0])
        metrics = [None] * len(self.lanes)
        for index, (stacked, hyper, limits) in enumerate(self.lanes):
            if not active[index]:
                continue
            stacked, trial_metrics = self.compiled(stacked, hyper, limits, epoch, self.data)
            self.lanes[index] = (stacked, hyper, limits)
            metrics[index] = {key: value[0] for key, value in jax.device_get(trial_metrics).items()}
        return metrics, [self.split(stacked)[0] for stacked, _, _ in self.lanes]


def train_trials(
    trials: list[Trial],
    train_data: dict,
    *,
    resume: bool,
    label: str,
    devices=None,
    on_epoch_end=None,
    judge=None,
) -> list[Trial]:
    """Trains one group (trials of one kind, of equal shapes and batch size) to each trial's
    epochs, with the epoch of their kind (``jaxclip.train.epoch.epoch_body``), through the
    host loop of a single run (``jaxclip.train.trainer``).

    One trial's training step's work (``RunKind.step_flops``) picks the layout on a CPU (see
    ``in_turn_for``). Finished and diverged trials are left alone on resume. Returns the
    trials that trained here. ``judge``: the host loop's (a pruner's verdict after an epoch).
    """
    todo = [t for t in trials if not (resume and is_finished(t))]
    if not todo:
        return []
    devices = group_devices(devices or jax.local_devices(), len(todo))
    kind = todo[0].kind
    make_body = functools.partial(epoch_body, kind)
    with contextlib.ExitStack() as stack:
        states = [
            stack.enter_context(
                t.run.open(t.kind.init_state, resume=resume and (t.run.path / RUN_FILE).is_file())
            )
            for t in todo
        ]
        data = {"audio": train_data["audio"], "video": train_data["video"]}
        if in_turn_for(devices, kind.step_flops()):
            runner = InTurn(make_body, states, todo, data, devices[0])
        else:
            runner = AtOnce(make_body, states, todo, data, devices)
        lanes = [Lane(t.name, t.run, int(s["epoch"])) for t, s in zip(todo, states, strict=True)]
        train_lanes(runner, lanes, label=label, trials=True, on_epoch_end=on_epoch_end, judge=judge)
    return todo


def trial_dir(sweep_dir, name: str) -> Path:
    return Path(sweep_dir) / "trials" / name
