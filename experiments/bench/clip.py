"""``steve-audio bench clip``: the JAX trainer against torch, float32 eager and bf16 autocast.

The contenders run in one process, alternating round by round, so a slow phase of the machine
hits them all alike. The JAX trainer is timed as a user runs it: ``train-clip``'s run loop in
steady-state epochs, bookkeeping included, at ``--precision``. Printed: samples/s of each
trainer, their ratios, each one's floating-point work a step, the rate it reached and its share
of the host's peak at its precision (``experiments.bench.work``), and the GEMM rate of each
product form of a layer. With ``--precision bf16`` it then trains both precisions for the same
epochs on ``synth`` data and prints their validation R@10 and loss side by side.

Where torch's bf16 products are not native (a CPU without AVX-512 BF16 or AMX runs them at a
fraction of float32's rate), the bf16-autocast peer would take hours; a short product decides,
and ``--torch-bf16`` runs it anyway.
"""

import platform
import statistics

import jax
import numpy as np

from experiments.bench.profile import print_epoch_profile
from experiments.bench.timing import product_rates, spread, timed_run_epochs
from experiments.bench.work import Measures, peak_line, work_line
from jaxclip.clip.config import ClipConfig
from jaxclip.clip.run import ClipRun, clip_step_flops
from jaxclip.train.config import TrainConfig
from jaxclip.train.runners import make_epoch
from policy_bridge.peers import torch_clip_trainer, torch_description


def _jax_trainer(config, train_config, data_np, steps):
    """``train-clip``'s own run loop (``train_run``), resumed for a few epochs a round."""
    one_round = timed_run_epochs(ClipRun(config, train_config), data_np)
    return lambda: steps * train_config.batch_size / one_round()


TARGETS = {
    # (contender, precision): the targets for jax / contender.
    ("torch float32 eager", "float32"): 1.0,
    ("torch float32 eager", "bf16"): 2.0,
    ("torch bf16 autocast", "bf16"): 1.0,
}


CLIP_MEASURES = Measures(jax=_jax_trainer, torch=torch_clip_trainer, product_rates=product_rates)


def run_bench_clip(args, measures: Measures = CLIP_MEASURES) -> int:
    config, batch_size, steps, precision = ClipConfig(), args.batch_size, args.steps, args.precision
    train_config = TrainConfig(
        batch_size=batch_size, precision=precision, matmul_precision=args.matmul_precision
    )
    rng = np.random.default_rng(0)
    data_np = {
        "audio": rng.standard_normal((steps * batch_size, 527), np.float32),
        "video": rng.standard_normal((steps * batch_size, 512), np.float32),
    }
    print(
        f"machine: {platform.processor() or platform.machine()}, "
        f"{jax.devices()[0].device_kind}, jax {jax.__version__}, {torch_description()}"
    )
    print(
        f"paper architecture, batch {batch_size}, {steps} steps an epoch, {args.rounds} rounds; "
        f"jax --precision {precision} --matmul-precision {args.matmul_precision}, timed "
        "through train-clip's run loop"
    )
    jax_name = f"jax {precision} (train-clip)"
    contenders = {
        jax_name: measures.jax(config, train_config, data_np, steps),
        "torch float32 eager": measures.torch(data_np, batch_size, steps, 0, autocast=False),
    }
    native, bf16_rate, float32_rate = measures.torch_bf16_probe()
    if native or args.torch_bf16:
        contenders["torch bf16 autocast"] = measures.torch(
            data_np, batch_size, steps, 0, autocast=True
        )
    else:
        print(
            f"torch bf16 autocast: skipped: torch's bf16 products run at {bf16_rate / 1e9:.1f} "
            f"GFLOP/s here against {float32_rate / 1e9:.0f} in float32 (no native bf16 on this "
            "CPU), so its rounds would take hours; --torch-bf16 runs it anyway"
        )
    peers = [name for name in contenders if name != jax_name]
    for name in peers:
        contenders[name]()  # Warm-up round: allocator and thread pool start-up.
    rates = {name: [] for name in contenders}
    for _ in range(args.rounds):
        for name, one_round in contenders.items():
            rates[name].append(one_round())
    medians = {name: statistics.median(values) for name, values in rates.items()}
    for name in contenders:
        print(f"{name:26s} {spread(rates[name])} samples/s")
    for torch_name in peers:
        target = TARGETS.get((torch_name, precision))
        wanted = f"  (target >= {target:.1f}x)" if target else ""
        ratios = [j / t for j, t in zip(rates[jax_name], rates[torch_name], strict=True)]
        print(f"jax / {torch_name}: {spread(ratios, '.2f')}x{wanted}")
    step_flops = clip_step_flops(config.audio, config.video, batch_size)
    print(
        f"work of a step, from the layer shapes (products: forward, both gradients, the "
        f"{batch_size}x{batch_size} logits): {step_flops / 1e9:.2f} GFLOP"
    )
    precisions = {
        jax_name: precision,
        "torch float32 eager": "float32",
        "torch bf16 autocast": "bf16",
    }
    peaks = {
        p: measures.host_peak(p, torch_too=p != "bf16" or native)
        for p in dict.fromkeys(precisions[name] for name in contenders)
    }
    for name, peak in peaks.items():
        print(peak_line(name, peak))
    for name in contenders:
        steps_per_second = medians[name] / batch_size
        print(work_line(name, step_flops, steps_per_second, peaks[precisions[name]]))
    print("the products of a layer, 1024^3, jax GFLOP/s:")
    for form, rate in measures.product_rates().items():
        print(f"  {form:14s} {rate:7.0f}")
    if args.profile:
        print_epoch_profile(
            f"jax {precision} epoch",
            make_epoch(ClipRun(config, train_config)),
            ClipRun(config, train_config).init_state(),
            jax.device_put(data_np),
            steps,
        )
    if precision == "bf16":
        _print_quality(config, batch_size)
    return 0


QUALITY_EPOCHS, QUALITY_TRAIN_BATCHES, QUALITY_VAL_ROWS = 24, 8, 2048


def _print_quality(config, batch_size) -> None:
    """Trains float32 and bf16 alike on ``synth`` data and prints validation side by side."""
    from jaxclip.clip.training import validation_metrics
    from jaxclip.data.synth import synthesize

    train = synthesize(QUALITY_TRAIN_BATCHES * batch_size, seed=0)
    val = synthesize(QUALITY_VAL_ROWS, seed=1)
    data = jax.device_put({"audio": train["audio"], "video": train["video"]})
    results = {}
    for precision in ("float32", "bf16"):
        train_config = TrainConfig(batch_size=batch_size, precision=precision)
        kind = ClipRun(config, train_config)
        state, run_epoch = kind.init_state(), make_epoch(kind)
        for _ in range(QUALITY_EPOCHS):
            state, _ = run_epoch(state, data)
        results[precision] = validation_metrics(state, val, config, batch_size)
    print(
        f"quality: {QUALITY_EPOCHS} epochs of {QUALITY_TRAIN_BATCHES * batch_size} synth pairs, "
        f"validation on {QUALITY_VAL_ROWS} held-out pairs"
    )
    print(f"  {'metric':14s} {'float32':>9s} {'bf16':>9s} {'bf16/float32':>13s}")
    for key in ("val_a2v_r10", "val_v2a_r10", "val_loss"):
        full, half = results["float32"][key], results["bf16"][key]
        ratio = f"{half / full:.3f}" if full else "-"
        print(f"  {key:14s} {full:9.4f} {half:9.4f} {ratio:>13s}")
    print("  (target: R@10 within 5 % of float32)")
