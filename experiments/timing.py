"""Timing helpers shared by the benchmarks."""

import time

import jax


def timed_jax_epochs(run_epoch, state, data):
    """Compiles ``run_epoch`` once; returns ``one_epoch() -> seconds`` that carries the state.

    The state is donated each call, so the latest one is kept here between calls.
    """
    compiled = run_epoch.lower(state, data).compile()
    holder = {"state": state}

    def one_epoch() -> float:
        started = time.perf_counter()
        holder["state"], metrics = compiled(holder["state"], data)
        jax.block_until_ready(metrics)
        return time.perf_counter() - started

    return one_epoch
