"""Where an epoch's time goes: XLA's own per-operation trace of one compiled epoch.

``jax.profiler`` records every operation ("thunk") the CPU runtime executes. Summed by kind,
they show how much of the step is matrix products (``ynn_fusion``: YNNPACK's GEMMs, which
reach AMX in bf16; ``dot_general``: products XLA runs itself, in float32), element-wise
fusions, transposes (``copy_bitcast``/``transpose``), the PRNG and the data gathers. Thunks
run on the runtime's threads concurrently, so the sum is thread time and can exceed the wall.
"""

import collections
import gzip
import json
import re
import tempfile
from pathlib import Path

import jax

# Trace events that wrap the thunks rather than being work of their own.
_WRAPPERS = ("$", "ThunkExecutor", "SlinkyThreadPool", "PjitFunction")


def profile_epoch(compiled, state, data) -> tuple[dict, dict]:
    """Runs ``compiled(state, data)`` once under the profiler; returns ``(state, ms_by_kind)``
    with the thread milliseconds of each kind of operation, largest first."""
    with tempfile.TemporaryDirectory(prefix="steve-audio-profile-") as folder:
        jax.profiler.start_trace(folder, create_perfetto_trace=True)
        try:
            state, metrics = compiled(state, data)
            jax.block_until_ready(metrics)
        finally:
            jax.profiler.stop_trace()
        traces = sorted(Path(folder).rglob("*.json.gz"))
        if not traces:
            return state, {}
        with gzip.open(traces[-1]) as trace_file:
            trace = json.load(trace_file)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    by_kind = collections.Counter()
    for event in events:
        name = event.get("name", "")
        if event.get("ph") != "X" or name.startswith(_WRAPPERS) or "stop_trace" in name:
            continue
        by_kind[re.sub(r"\.\d+$", "", name)] += event.get("dur", 0) / 1e3
    return state, dict(by_kind.most_common())


def print_profile(label: str, by_kind: dict, steps: int, top: int = 12) -> None:
    total = sum(by_kind.values())
    if not total:
        print(f"{label}: the profiler recorded no operations")
        return
    print(f"{label}: thread ms per step by kind of XLA operation ({total / steps:.1f} in all)")
    for kind, ms in list(by_kind.items())[:top]:
        print(f"  {kind:32s} {ms / steps:8.1f}  {ms / total:6.1%}")


def print_epoch_profile(label: str, run_epoch, state, data, steps: int) -> None:
    """Compiles ``run_epoch``, runs one warm-up epoch, profiles the next and prints it."""
    compiled = run_epoch.lower(state, data).compile()
    state, metrics = compiled(state, data)
    jax.block_until_ready(metrics)
    _, by_kind = profile_epoch(compiled, state, data)
    print_profile(label, by_kind, steps)
