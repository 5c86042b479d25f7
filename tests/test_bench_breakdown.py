"""Where a prior step's time goes: the products-alone program does exactly the products the
compiled step does, both counted from XLA's optimized program (not from the layer list), and
the breakdown's arithmetic by hand."""

import dataclasses
import re
import time

import jax
import numpy as np
import pytest

from experiments.bench.breakdown import (
    breakdown_lines,
    products_program,
    seconds_of,
)
from prior.config import PriorConfig, PriorObjective, default_prior_train_config
from prior.training import PriorRun, prior_layers, prior_step_flops

# Small, but no dimension of 1: XLA rewrites a product with a unit dimension into other ops.
CONFIG = PriorConfig(input_dim=6, condition_dim=5, hidden_dim=8, latent_dim=3)
BATCH = 16


def compiled_dot_flops(hlo: str) -> int:
    """2 x output elements x contracted size, summed over every ``dot`` of an optimized HLO
    module; each operand's shape is read from the line that defines it."""
    shapes = {}
    for name, dims in re.findall(r"(%[\w.-]+) = \w+\[([\d,]*)\]", hlo):
        shapes[name] = [int(d) for d in dims.split(",") if d]
    flops = 0
    for out, lhs, contracting in re.findall(
        r"= \w+\[([\d,]*)\]\S* dot\((%[\w.-]+), %[\w.-]+\), lhs_contracting_dims=\{([\d,]*)\}", hlo
    ):
        out_elements = int(np.prod([int(d) for d in out.split(",") if d]))
        contracted = int(np.prod([shapes[lhs][int(d)] for d in contracting.split(",")]))
        flops += 2 * out_elements * contracted
    return flops


def test_the_counter_by_hand():
    hlo = (
        "%a.1 = f32[4,3]{1,0} parameter(0)\n"
        "%b = f32[5,3]{1,0} parameter(1)\n"
        "ROOT %dot.2 = f32[4,5]{1,0} dot(%a.1, %b), lhs_contracting_dims={1}, "
        "rhs_contracting_dims={1}\n"
    )
    assert compiled_dot_flops(hlo) == 2 * 4 * 5 * 3


def test_the_compiled_step_does_exactly_the_counted_products():
    train_config = dataclasses.replace(default_prior_train_config(), batch_size=BATCH)
    kind = PriorRun(CONFIG, PriorObjective(), train_config)
    state = kind.init_state()
    batch = {
        "audio": np.ones((BATCH, CONFIG.condition_dim), np.float32),
        "video": np.ones((BATCH, CONFIG.input_dim), np.float32),
    }
    step = jax.jit(kind.make_step(kind.hyper_of()))
    hlo = step.lower(state, batch, jax.random.PRNGKey(0)).compile().as_text()
    assert compiled_dot_flops(hlo) == prior_step_flops(CONFIG, BATCH)


def test_the_products_alone_carry_the_steps_matmul_precision():
    layers = prior_layers(CONFIG)
    for matmul_precision in ("highest", "high", "default"):
        run, operands = products_program(layers, [BATCH], "float32", matmul_precision)
        dots = re.findall(r"dot_general.*", run.lower(operands).as_text())
        written = f"precision = [{matmul_precision.upper()}, {matmul_precision.upper()}]"
        assert len(dots) == 17 and all(written in dot for dot in dots), matmul_precision


@pytest.mark.parametrize("slices", [[BATCH], [7, 9]])
def test_the_products_alone_are_the_steps_products(slices):
    run, operands = products_program(prior_layers(CONFIG), slices, "float32")
    hlo = run.lower(operands).compile().as_text()
    assert compiled_dot_flops(hlo) == prior_step_flops(CONFIG, sum(slices))
    products = run(operands)
    x, w, g = operands[-1]  # The decoder's output layer of the last slice, by numpy.
    forward, weight_gradient, input_gradient = products[-1]
    np.testing.assert_allclose(forward, np.asarray(x) @ np.asarray(w).T, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        weight_gradient, np.asarray(g).T @ np.asarray(x), rtol=1e-5, atol=1e-5
    )
    np.testing.assert_allclose(input_gradient, np.asarray(g) @ np.asarray(w), rtol=1e-5, atol=1e-5)
    x, w, g = operands[len(prior_layers(CONFIG)) // 2]  # The decoder's first layer: z only.
    lead = products[len(prior_layers(CONFIG)) // 2][2]
    assert lead.shape == (slices[0], CONFIG.latent_dim)
    np.testing.assert_allclose(
        lead, np.asarray(g) @ np.asarray(w)[:, : CONFIG.latent_dim], rtol=1e-5, atol=1e-5
    )
    assert len(products[0]) == 2  # The encoder's first layer: data, no input gradient.
    again = products_program(prior_layers(CONFIG), slices, "float32")[1]
    assert all(
        np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(operands), jax.tree.leaves(again), strict=True)
    )


def test_the_products_alone_read_the_precision():
    """bf16: each product of bf16-rounded operands (float32 accumulation), as the step's."""
    from jaxclip.nn.layers import matmul_nt

    slices = [BATCH]
    run, operands = products_program(prior_layers(CONFIG), slices, "bf16")
    products = run(operands)
    for (x, w, _), (forward, *_) in zip(operands, products, strict=True):
        np.testing.assert_array_equal(forward, matmul_nt(x, w, "bf16"))
    x, w, g = operands[-1]
    _, weight_gradient, input_gradient = products[-1]
    exact = np.asarray(g).T @ np.asarray(x)
    assert not np.allclose(weight_gradient, exact, rtol=1e-6, atol=0)  # Rounded operands...
    np.testing.assert_allclose(weight_gradient, exact, rtol=0.05, atol=0.05)  # ... of these.
    lead_x, lead_w, lead_g = operands[len(prior_layers(CONFIG)) // 2]
    lead = products[len(prior_layers(CONFIG)) // 2][2]
    exact_lead = np.asarray(lead_g) @ np.asarray(lead_w)[:, : CONFIG.latent_dim]
    assert not np.allclose(lead, exact_lead, rtol=1e-6, atol=0)
    np.testing.assert_allclose(lead, exact_lead, rtol=0.05, atol=0.05)


def test_the_breakdown_by_hand():
    peak = {"peak": 200e9}
    # 62.5 ms of products: 8 GFLOP at 128 GFLOP/s, 64 % of 200; 100 ms more for the epoch,
    # 100 more for the loop: each 38.1 % of its 262.5 ms.
    lines = breakdown_lines(0.0625, 0.1625, 0.2625, 8_000_000_000, peak)
    assert lines == [
        "where a jax step's time goes (ms a step, medians):",
        "  its products alone, at the step's shapes     62.5   128.0 GFLOP/s = 64.0% of the "
        "host's peak",
        "  + the rest of the compiled step           +100.0    38.1% (LayerNorms, activations, "
        "concatenations, noise, AdamW, batch gathers)",
        "  + the host's share in the run loop        +100.0    38.1% (metrics, best, progress bar)",
        "  = a step of the run loop                   262.5",
    ]
    slower = breakdown_lines(0.050, 0.060, 0.055, 8_000_000_000, peak)[3]
    assert "-5.0" in slower and "-9.1%" in slower  # A loop timed faster than the epoch shows so.


def test_a_call_is_timed_until_what_it_returns_is_ready():
    class Pending:  # What a dispatched JAX computation returns: ready only when waited for.
        waited = False

        def block_until_ready(self):
            time.sleep(0.05)
            Pending.waited = True
            return self

    assert 0.05 <= seconds_of(Pending) < 5 and Pending.waited


def test_the_prior_bench_times_a_step_of_each_on_the_steps_row_slices():
    """Every timing a stand-in second: the products' round is ``steps`` calls of the products
    program, the epoch's one call of an epoch of ``steps`` steps; the products on the slices
    the step runs side by side (two on a CPU device), at the run's precisions."""
    from experiments.bench import prior as bench_prior

    seen = {"slices": None, "calls": 0, "epochs": []}
    real_program = bench_prior.products_program

    def program(layers, slices, precision, matmul_precision):
        seen["slices"], seen["precisions"] = slices, (precision, matmul_precision)
        return real_program(layers, slices, precision, matmul_precision)

    def one_second(call):
        seen["calls"] += 1
        out = call()
        if isinstance(out, dict):  # An epoch's metrics: its steps' losses, stacked.
            seen["epochs"].append(out["loss"].shape)
        return 1.0

    train_config = dataclasses.replace(
        default_prior_train_config(), batch_size=BATCH, precision="bf16", matmul_precision="high"
    )
    kind = PriorRun(CONFIG, PriorObjective(), train_config)
    rng = np.random.default_rng(0)
    data = {
        "audio": rng.standard_normal((4 * BATCH, CONFIG.condition_dim), np.float32),
        "video": rng.standard_normal((4 * BATCH, CONFIG.input_dim), np.float32),
    }
    products, epoch = bench_prior._breakdown_rounds(kind, data, 4, program, one_second)
    assert seen["slices"] == [BATCH // 2, BATCH // 2]
    assert seen["precisions"] == ("bf16", "high")
    assert (products(), seen["calls"]) == (4.0, 4)
    assert (epoch(), epoch(), seen["calls"]) == (1.0, 1.0, 6)
    assert seen["epochs"] == [(4,), (4,)]  # Each a whole epoch, the state carried on.


def test_the_prior_bench_prints_its_ratios_work_and_breakdown(capsys):
    """Stand-in contenders of known seconds: 2 steps of 2048 rows an epoch, JAX 0.1 s (40,960
    samples/s, 50 ms a step of its loop), torch 0.2 s and 0.125 s; the breakdown's rounds
    60 and 80 ms, and every timing in the same alternating rounds."""
    from experiments.bench import prior as bench_prior
    from experiments.cli.parser import build_parser

    order = []

    def timing(name, seconds):
        return lambda: order.append(name) or seconds

    torch_seconds = {2: 0.2, 0: 0.125}
    peak = {"rates": {"jnp.dot": 400e9}, "best": "jnp.dot", "peak": 400e9, "threads": 2}
    measures = dataclasses.replace(
        bench_prior.PRIOR_MEASURES,
        jax=lambda data, config: timing("jax", 0.1),
        torch=lambda data, batch, workers, device: timing(
            f"torch {workers}", torch_seconds[workers]
        ),
        host_peak=lambda precision, device: peak,
        breakdown_rounds=lambda kind, data, steps: (
            timing("products", 0.060),
            timing("epoch", 0.080),
        ),
    )
    args = build_parser().parse_args(["bench", "prior", "--steps", "2", "--rounds", "3"])
    assert bench_prior.run_bench_prior(args, measures) == 0
    out = capsys.readouterr().out
    assert "jax float32 (train-prior)          40960–40960–40960 samples/s" in out
    assert "jax / num_workers=2: 2.00x  (target >= 2x)" in out
    assert "jax / num_workers=0: 1.25x  (target >= 1.2x)" in out
    flops = prior_step_flops(PriorConfig(), 2048)
    assert f"{flops / 1e9 * 20:.1f} GFLOP/s" in out  # 20 steps a second.
    lines = out.splitlines()
    breakdown = lines[lines.index("where a jax step's time goes (ms a step, medians):") :]
    assert "30.0" in breakdown[1] and f"{flops / 0.030 / 1e9:.1f} GFLOP/s" in breakdown[1]
    assert "+10.0" in breakdown[2] and "20.0%" in breakdown[2]
    assert "+10.0" in breakdown[3] and "20.0%" in breakdown[3]
    assert breakdown[4].endswith("50.0")
    # The warm-up, then 3 rounds, each of every timing in turn.
    assert order == ["jax", "torch 2", "torch 0", "products", "epoch"] * 4
