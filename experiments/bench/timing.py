"""Timing helpers shared by the benchmarks."""

import contextlib
import io
import statistics
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxclip.train.run import train_run


def spread(values, form: str = ".0f") -> str:
    """min–median–max of the rounds' figures."""
    low, mid, high = min(values), statistics.median(values), max(values)
    return f"{low:{form}}–{mid:{form}}–{high:{form}}"


def timed_run_epochs(kind, train_data: dict, epochs_per_round: int = 4, **options):
    """Times epochs the way a user gets them: through the commands' own run loop.

    A run of ``kind`` on ``train_data``, without validation (``jaxclip.train.run.train_run``,
    which takes ``options`` too: devices, data placement). Each round resumes the
    run for ``epochs_per_round`` more epochs and returns the median seconds between the ends
    of consecutive epochs, so the host's bookkeeping (metrics, ``best``, the progress bar) is
    counted. The round's first epoch (after the compile) and its last (the end-of-run
    checkpoint, which a run writes only every ``checkpoint_every`` epochs) are left out.
    """
    if epochs_per_round < 3:
        raise ValueError("a round needs at least 3 epochs to time one steady-state epoch")
    # Removed with the returned function (or at exit): a paper-size checkpoint is 250 MB.
    scratch = tempfile.TemporaryDirectory(prefix="steve-audio-bench-")
    run_dir = Path(scratch.name) / "run"
    holder = {"epochs": 0, "scratch": scratch}

    def one_round() -> float:
        ends = []
        resume = holder["epochs"] > 0
        holder["epochs"] += epochs_per_round
        with contextlib.redirect_stderr(io.StringIO()):  # The run's progress bar and notes.
            train_run(
                kind,
                run_dir,
                train_data,
                None,
                epochs=holder["epochs"],
                checkpoint_every=10**6,  # Only the end-of-round checkpoint, not timed.
                resume=resume,
                on_epoch_end=lambda epoch: ends.append(time.perf_counter()),
                **options,
            )
        return statistics.median(np.diff(ends[:-1]))

    return one_round


def product_rates(size: int = 1024, repeats: int = 10) -> dict:
    """GFLOP/s of the three products of a layer, ``size``^3, in bf16 (float32 accumulation)
    and float32: NN ``x @ w`` (input gradient), NT ``x @ w.T`` (forward) and TN ``x.T @ g``
    (the weight gradient as plain autodiff writes it)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((size, size), np.float32)
    b = rng.standard_normal((size, size), np.float32)
    forms = {"NN": ((1,), (0,)), "NT": ((1,), (1,)), "TN": ((0,), (0,))}
    rates = {}
    for dtype in (jnp.bfloat16, jnp.float32):
        x, y = jnp.asarray(a, dtype), jnp.asarray(b, dtype)
        for form, contracting in forms.items():
            dims = (contracting, ((), ()))
            dot = jax.jit(
                lambda p, q, dims=dims: jax.lax.dot_general(
                    p, q, dims, preferred_element_type=jnp.float32
                )
            )
            jax.block_until_ready(dot(x, y))
            best = np.inf
            for _ in range(3):
                started = time.perf_counter()
                for _ in range(repeats):
                    out = dot(x, y)
                jax.block_until_ready(out)
                best = min(best, (time.perf_counter() - started) / repeats)
            rates[f"{jnp.dtype(dtype).name} {form}"] = 2 * size**3 / best / 1e9
    return rates
