"""Where an epoch's time goes: XLA's own per-operation trace of one compiled epoch.

``jax.profiler`` records every operation ("thunk") the CPU runtime executes, and an
``end: <name>`` event when the runtime sees it done. Summed by kind, they show how much of the
step is matrix products (``ynn_fusion``: YNNPACK's GEMMs, which reach AMX in bf16, together
with element-wise work YNNPACK fuses into them), element-wise fusions, transposes
(``copy_bitcast``/``transpose``), the PRNG and the data gathers.

Most thunks do their work inside their own event. A few are asynchronous: XLA's own products
(``dot_general``, run by Eigen; in float32 these are the "TN" weight gradients) only launch
their work in the event, and it then runs on the runtime's threads without events of its own,
until the ``end:`` event. Their event time says nothing about their cost, so the summary
reports them apart, by the time from launch to done, and counts what the traced events leave
of the threads' time: that remainder is the asynchronous work plus idle time.
"""

import collections
import dataclasses
import gzip
import json
import re
import statistics
import tempfile
from pathlib import Path

import jax

# Trace events that wrap the thunks, or bookkeeping of the runtime, rather than work; a loop's
# or a branch's thunk spans its body, whose thunks have events of their own.
_WRAPPERS = ("$", "ThunkExecutor", "SlinkyThreadPool", "PjitFunction", "ThreadpoolListener")
_CONTROL_FLOW = ("while", "conditional", "call")
_DONE = "end: "
# A kind whose median completion comes this much after its event's end is asynchronous; the
# synchronous kinds' medians are within a few microseconds of zero.
ASYNC_LAG_US = 100.0
# The calling thread and the client's thread run a few thunks too (the loop's condition, small
# copies); a thread counts as one of the runtime's only with this share of the busiest one's.
WORKER_SHARE = 0.05


@dataclasses.dataclass(frozen=True)
class TraceSummary:
    """One traced call, per kind of operation, in milliseconds (µs in the trace / 1e3)."""

    wall_ms: float  # First thunk's start to the last completion.
    threads: int  # The runtime's threads: those that ran a real share of the thunks.
    traced_ms: dict  # kind -> summed event time of its synchronous thunks, largest first.
    launched_ms: dict  # kind -> summed launch-to-done time of an asynchronous kind.
    counts: dict  # kind -> how many thunks of that kind ran.

    def untraced_ms(self) -> float:
        """The threads' time that no synchronous event covers: asynchronous work and idle."""
        return self.threads * self.wall_ms - sum(self.traced_ms.values())


def _kind(name: str) -> str:
    return re.sub(r"\.\d+$", "", name)


def summarise_trace(events: list[dict]) -> TraceSummary:
    """Sums a Chrome-format trace's complete ("X") events by kind of XLA operation."""
    thunks = sorted(
        (
            event
            for event in events
            if event.get("ph") == "X"
            and not event.get("name", "").startswith(_WRAPPERS)
            and _kind(event.get("name", "").removeprefix(_DONE)) not in _CONTROL_FLOW
            and "stop_trace" not in event.get("name", "")
        ),
        key=lambda event: event["ts"],
    )
    started = collections.defaultdict(collections.deque)  # name -> its thunks not yet done
    lags, spans = collections.defaultdict(list), collections.defaultdict(list)
    durations, busy = collections.defaultdict(list), collections.Counter()
    first, last = float("inf"), float("-inf")
    for event in thunks:
        name, start, end = event["name"], event["ts"], event["ts"] + event.get("dur", 0)
        first, last = min(first, start), max(last, end)
        if name.startswith(_DONE):
            launched = started[name[len(_DONE) :]]
            if launched:
                thunk = launched.popleft()
                kind = _kind(thunk["name"])
                lags[kind].append(start - thunk["ts"] - thunk.get("dur", 0))
                spans[kind].append(start - thunk["ts"])
            continue
        started[name].append(event)
        durations[_kind(name)].append(event.get("dur", 0))
        busy[event.get("tid")] += event.get("dur", 0)
    traced, launched_ms = collections.Counter(), collections.Counter()
    for kind, times in durations.items():
        if lags[kind] and statistics.median(lags[kind]) > ASYNC_LAG_US:
            launched_ms[kind] = sum(spans[kind]) / 1e3
        else:
            traced[kind] = sum(times) / 1e3
    return TraceSummary(
        wall_ms=max(last - first, 0) / 1e3,
        threads=sum(time >= WORKER_SHARE * max(busy.values(), default=0) for time in busy.values()),
        traced_ms=dict(traced.most_common()),
        launched_ms=dict(launched_ms.most_common()),
        counts={kind: len(times) for kind, times in durations.items()},
    )


def profile_epoch(compiled, state, data) -> tuple[dict, TraceSummary | None]:
    """Runs ``compiled(state, data)`` once under the profiler; returns ``(state, summary)``,
    the summary ``None`` if the profiler wrote no trace."""
    with tempfile.TemporaryDirectory(prefix="steve-audio-profile-") as folder:
        jax.profiler.start_trace(folder, create_perfetto_trace=True)
        try:
            state, metrics = compiled(state, data)
            jax.block_until_ready(metrics)
        finally:
            jax.profiler.stop_trace()
        traces = sorted(Path(folder).rglob("*.json.gz"))
        if not traces:
            return state, None
        with gzip.open(traces[-1]) as trace_file:
            trace = json.load(trace_file)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    return state, summarise_trace(events)


def print_profile(label: str, summary: TraceSummary | None, steps: int, top: int = 12) -> None:
    if summary is None or not summary.traced_ms:
        print(f"{label}: the profiler recorded no operations")
        return
    capacity = summary.threads * summary.wall_ms
    traced = sum(summary.traced_ms.values())
    print(
        f"{label}, per step: {summary.wall_ms / steps:.1f} ms of wall time on "
        f"{summary.threads} runtime threads ({capacity / steps:.1f} thread ms)"
    )
    print(f"  thread ms of the operations that run inside their own event ({traced / steps:.1f}):")
    for kind, ms in list(summary.traced_ms.items())[:top]:
        print(f"    {kind:32s} {ms / steps:8.1f}  {ms / capacity:6.1%} of the threads")
    for kind, ms in summary.launched_ms.items():
        count = summary.counts[kind] / steps
        if count < 1:
            continue  # Once an epoch, not part of the step.
        print(
            f"  {kind}: {count:.0f} a step run asynchronously, untraced; launch to done "
            f"{ms / summary.counts[kind]:.2f} ms each ({ms / steps:.1f} ms a step, overlapping)"
        )
    print(
        f"  untraced thread time (asynchronous work, and idle): "
        f"{summary.untraced_ms() / steps:.1f} ms ({summary.untraced_ms() / capacity:.1%})"
    )


def print_epoch_profile(label: str, run_epoch, state, data, steps: int) -> None:
    """Compiles ``run_epoch``, runs one warm-up epoch, profiles the next and prints it."""
    compiled = run_epoch.compile_for(state, data)
    state, metrics = compiled(state, data)
    jax.block_until_ready(metrics)
    _, summary = profile_epoch(compiled, state, data)
    print_profile(label, summary, steps)
