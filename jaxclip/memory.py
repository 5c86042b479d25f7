"""Will a run fit? Its memory estimated from shapes alone, before anything is allocated:
a run too large for its device is refused at once, not after minutes of allocating."""

import os

import jax

from jaxclip.errors import UserInputError


def available_memory_bytes(meminfo_path: str = "/proc/meminfo") -> int | None:
    """MemAvailable from /proc/meminfo (where there is no such file, the free pages)."""
    try:
        with open(meminfo_path) as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    pages = os.sysconf("SC_AVPHYS_PAGES") if hasattr(os, "sysconf") else None
    return pages * os.sysconf("SC_PAGE_SIZE") if pages else None


def device_memory_bytes(device, host_available=available_memory_bytes) -> int | None:
    """What one device may allocate: an accelerator's limit, or the host's available memory
    (``host_available()``) for a CPU device (every CPU device of a process shares it)."""
    if device.platform == "cpu":
        return host_available()
    stats = device.memory_stats() or {}
    return stats.get("bytes_limit")


FLOAT_BYTES = 4
ADAM_COPIES = 3  # The parameters and AdamW's two moments, all float32.


def step_estimate(
    matrices: list[tuple[int, int]], vectors: int, batch_size: int, extra_per_step: int = 0
) -> dict[str, int]:
    """Bytes of a training step, from the layer shapes alone (nothing is built or traced).

    ``matrices``: each weight's ``(in, out)``, with a bias of ``out``; ``vectors``: all other
    parameters' sizes together. ``state``: the parameters and AdamW's moments;
    ``gradients``: one more copy of the parameters. ``activations``: per weight, the step
    keeps its input rows (for the weight's gradient) and its output rows (for the input's),
    and the backward pass holds a gradient of each: ``2 * batch * (in + out)`` floats.
    ``extra_per_step``: what else one step holds, such as a contrastive loss's logits.
    """
    params = sum(i * o + o for i, o in matrices) + vectors
    widths = sum(i + o for i, o in matrices)
    return {
        "state": ADAM_COPIES * FLOAT_BYTES * params,
        "gradients": FLOAT_BYTES * params,
        "activations": 2 * FLOAT_BYTES * batch_size * widths + extra_per_step,
    }


def check_fits(
    estimate: dict[str, int],
    devices,
    *,
    copies: int = 1,
    advice: str,
    host_available=available_memory_bytes,
) -> None:
    """Refuses ``copies`` runs of ``estimate`` (a sweep group's trials) data parallel over
    ``devices`` when they exceed a device's memory: each device holds the whole state and
    its share of the batch; CPU devices share the host's memory (``host_available()``)."""
    devices = list(devices)
    local = [d for d in devices if d.process_index == jax.process_index()] or devices
    on_cpu = local[0].platform == "cpu"
    needed = needed_bytes(estimate, len(devices), len(local) if on_cpu else 1, copies)
    available = device_memory_bytes(local[0], host_available)
    if available is None or needed <= available:
        return
    parts = ", ".join(f"{name} {format_size(copies * value)}" for name, value in estimate.items())
    trials = f" for {copies} trials" if copies > 1 else ""
    where = "the host's available memory" if on_cpu else f"one {local[0].platform} device's memory"
    raise UserInputError(
        f"training needs about {format_size(needed)}{trials} ({parts}), more than {where} "
        f"({format_size(available)}); {advice}"
    )


def needed_bytes(estimate: dict[str, int], devices: int, sharing: int, copies: int = 1) -> int:
    """Bytes that ``copies`` runs of ``estimate``, data parallel over ``devices``, take from
    one memory that ``sharing`` of those devices share (the host's, for CPU devices; 1 for an
    accelerator's own): each device holds the whole state and gradients and its share of the
    batch's activations."""
    per_device = estimate["state"] + estimate["gradients"] + estimate["activations"] // devices
    return copies * per_device * sharing


def format_size(num_bytes: int) -> str:
    for unit, scale in (("GiB", 1024**3), ("MiB", 1024**2), ("KiB", 1024)):
        if num_bytes >= scale:
            return f"{num_bytes / scale:.3g} {unit}"
    return f"{num_bytes} B"
