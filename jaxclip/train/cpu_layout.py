"""How training lays its work out on a CPU host: the one place that knows the host's cores.

The model's math never asks; the engine asks here, once per program, and on an accelerator
every answer is the plain layout (one kernel at a time fills it).

- **A prior's step on one CPU device** runs its networks on ``CPU_ROW_GROUPS`` slices of the
  batch's rows side by side: every row is independent up to the loss's sums, so the math is
  the same, but XLA's CPU runtime runs the slices' products concurrently, where the one
  narrow chain of a whole batch leaves a 2-core host partly idle (``bench prior``).
- **A sweep group's trials** on CPU devices are held side by side instead of ``vmap``-ped: the
  same per-trial epoch written once per trial, since XLA's CPU runtime runs the batched
  products of a vmapped step through a slower path than single products (``bench sweep``).
  The ``sweep`` command splits the CPU into one device per core
  (``jaxclip.parallel.devices.split_cpu_into_devices``) and spreads a group over them. Past
  ``MAX_SIDE_BY_SIDE`` trials a device the program's compile grows too long, and vmap stays.
- **A trial that fills the cores alone** (a step of ``IN_TURN_FLOPS`` or more) gains nothing
  from sharing them: such a group's trials train in turn, one after another on the one
  compiled epoch of a single trial.

BENCHMARKS.md has the figures each threshold rests on.
"""

import math

import jax

CPU_ROW_GROUPS = 2  # Row slices of a prior step on a single CPU device: one per core of two.
# Side by side, the program holds one copy of the epoch per trial of a device, so its compile
# grows with the group (small size: 12 trials compiled 4x as long as 4), where a vmapped group's
# compile does not. Larger groups stay vmapped; ``--max-parallel`` can chunk them instead.
MAX_SIDE_BY_SIDE = 8
# A trial whose step does this much work keeps every core busy by itself: trials side by side
# on a device per core then only split the cores between them, and lose to the same trials run
# one after another (the paper's size, 117 GFLOP a step, loses; the small size, 7.5, gains).
IN_TURN_FLOPS = 20 * 10**9


def _on_cpu(devices) -> bool:
    return all(device.platform == "cpu" for device in devices)


def row_groups_for(batch_sharding=None) -> int:
    """How many row slices a step runs side by side: ``CPU_ROW_GROUPS`` on a single CPU
    device, else one (an accelerator runs one kernel at a time; a sharded batch is already
    split over devices)."""
    mesh = getattr(batch_sharding, "mesh", None)
    single = mesh is None or mesh.size == 1
    return CPU_ROW_GROUPS if single and jax.default_backend() == "cpu" else 1


def row_slices(batch_size: int, groups: int) -> list[tuple[int, int]]:
    """``groups`` consecutive (start, stop) row ranges covering the batch, as even as can be."""
    bounds = [batch_size * index // groups for index in range(groups + 1)]
    pairs = zip(bounds[:-1], bounds[1:], strict=True)
    return [(start, stop) for start, stop in pairs if stop > start]


def side_by_side_for(devices, trials: int) -> bool:
    """Whether a group of ``trials`` on ``devices`` holds them side by side: on CPU devices, up
    to ``MAX_SIDE_BY_SIDE`` trials a device."""
    return _on_cpu(devices) and math.ceil(trials / len(devices)) <= MAX_SIDE_BY_SIDE


def in_turn_for(devices, step_flops: int | None) -> bool:
    """Whether a group's trials train in turn, each epoch one trial after another on the one
    compiled epoch of a single trial: on CPU devices, when a trial's step does
    ``IN_TURN_FLOPS`` work or more, enough to fill the cores alone."""
    return _on_cpu(devices) and step_flops is not None and step_flops >= IN_TURN_FLOPS
