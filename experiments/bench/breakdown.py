"""Where a training step's time goes: its products alone, at the step's own shapes and in its
own forms, against the compiled epoch and the run loop a user times.

Three figures a step, each a median of rounds that alternate with the bench's contenders: the
products by themselves (one compiled program of exactly the step's products), the compiled
epoch (the products and everything else the device does: LayerNorms, activations,
concatenations, the noise, AdamW, the batch gathers) and the run loop (the epoch and the
host's bookkeeping: metrics, ``best``, the progress bar). The differences are the shares the
rest takes.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxclip.nn.layers import matmul_nt
from jaxclip.train.epoch import with_matmul_precision


def layer_products(x, weight, grad_out, gradient_inputs: int, precision: str) -> list:
    """One layer's products as a step's autodiff of ``matmul_nt`` forms them: the forward, the
    weight gradient, and the input gradient of the first ``gradient_inputs`` columns (the form
    of ``jaxclip.nn.layers.apply_linear_to_concat``'s backward; all of them for a hidden
    layer, none for a layer of data)."""
    out, pull_weight = jax.vjp(lambda w: matmul_nt(x, w, precision), weight)
    products = [out, *pull_weight(grad_out)]
    if gradient_inputs:
        lead_weight = weight[:, :gradient_inputs]
        _, pull_lead = jax.vjp(
            lambda lead: matmul_nt(lead, lead_weight, precision), x[:, :gradient_inputs]
        )
        products.extend(pull_lead(grad_out))
    return products


def products_program(layers, row_slices, precision: str, matmul_precision: str = "highest"):
    """``(run, operands)``: a compiled program of a step's products alone, ``layers``
    (``jaxclip.train.work.DenseLayer``) on each of ``row_slices`` (the rows of each slice the
    step runs side by side), on fixed random operands, at the step's ``precision`` and
    ``matmul_precision`` (``jaxclip.train.epoch.with_matmul_precision``); ``run(operands)``
    returns every product."""
    rng = np.random.default_rng(0)
    operands, gradient_inputs = [], []
    for rows in row_slices:
        for layer in layers:
            shapes = ((rows, layer.inputs), (layer.outputs, layer.inputs), (rows, layer.outputs))
            operands.append(tuple(jnp.asarray(rng.standard_normal(s, np.float32)) for s in shapes))
            gradient_inputs.append(layer.gradient_inputs)

    def run(operands):
        return [
            layer_products(x, w, g, gradient_inputs[index], precision)
            for index, (x, w, g) in enumerate(operands)
        ]

    return jax.jit(with_matmul_precision(run, matmul_precision)), operands


def seconds_of(call) -> float:
    """Wall seconds of ``call()``, waiting for what it returns."""
    started = time.perf_counter()
    jax.block_until_ready(call())
    return time.perf_counter() - started


def breakdown_lines(products_s: float, epoch_s: float, loop_s: float, step_flops: int, peak: dict):
    """The lines of a step's breakdown, from its three timings (seconds a step, medians) and
    the host's peak (``experiments.bench.work.host_peak``)."""
    rate = step_flops / products_s
    rest, host = epoch_s - products_s, loop_s - epoch_s
    return [
        "where a jax step's time goes (ms a step, medians):",
        f"  its products alone, at the step's shapes {products_s * 1e3:8.1f}   "
        f"{rate / 1e9:.1f} GFLOP/s = {rate / peak['peak']:.1%} of the host's peak",
        f"  + the rest of the compiled step         {rest * 1e3:+8.1f}   {rest / loop_s:6.1%} "
        "(LayerNorms, activations, concatenations, noise, AdamW, batch gathers)",
        f"  + the host's share in the run loop      {host * 1e3:+8.1f}   {host / loop_s:6.1%} "
        "(metrics, best, progress bar)",
        f"  = a step of the run loop                {loop_s * 1e3:8.1f}",
    ]
