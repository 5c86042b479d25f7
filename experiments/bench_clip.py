"""``steve-audio bench clip``: the JAX trainer against a faithful torch baseline and jnp.dot.

The three contenders run in one process, alternating round by round, so a slow phase of the
machine hits them all alike. Printed: samples/s of each trainer at the given batch, their
ratio, and the JAX step's FLOP rate as a fraction of a 1024^3 fp32 ``jnp.dot``.
"""

import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.timing import timed_jax_epochs
from jaxclip.clip_training import init_clip_train_state, make_clip_epoch_fn
from jaxclip.config import ClipConfig, TrainConfig
from jaxclip.mapping import mapping_flops_per_sample


def clip_step_flops(config: ClipConfig, batch_size: int) -> float:
    """Matmul FLOPs of one training step: forward plus two backward matmuls per layer."""
    towers = mapping_flops_per_sample(config.audio) + mapping_flops_per_sample(config.video)
    similarity = 2 * batch_size * config.audio.out_dim
    return 3.0 * batch_size * (towers + similarity)


def _jax_trainer(config, train_config, data, steps):
    run_epoch = make_clip_epoch_fn(config, train_config)
    one_epoch = timed_jax_epochs(run_epoch, init_clip_train_state(config, train_config), data)
    return lambda: steps * train_config.batch_size / one_epoch()


def _torch_trainer(data_np, batch_size, steps, seed):
    import torch

    from policy_bridge.torch_mapping import AudioVideoProjections

    torch.manual_seed(seed)
    model = AudioVideoProjections().train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
    audio = torch.from_numpy(data_np["audio"])
    video = torch.from_numpy(data_np["video"])

    def one_round() -> float:
        order = torch.randperm(audio.shape[0])
        started = time.perf_counter()
        for step in range(steps):
            rows = order[step * batch_size : (step + 1) * batch_size]
            optimizer.zero_grad(set_to_none=True)
            loss = model(audio[rows], video[rows])
            loss.backward()
            optimizer.step()  # Once: the original's second step() per batch is a bug.
        return steps * batch_size / (time.perf_counter() - started)

    return one_round


def _matmul_rate(framework: str, repeats: int = 10):
    """FLOP/s of a 1024^3 fp32 matmul: ``jnp.dot`` (the target's yardstick) or ``torch.mm``
    (to show how much of the trainers' gap is the GEMM library rather than the trainer)."""
    x = np.random.default_rng(0).standard_normal((1024, 1024), np.float32)
    if framework == "jax":
        x, dot = jnp.asarray(x), jax.jit(jnp.dot)
    else:
        import torch

        x, dot = torch.from_numpy(x), torch.mm
    jax.block_until_ready(dot(x, x))

    def one_round() -> float:
        started = time.perf_counter()
        for _ in range(repeats):
            out = dot(x, x)
        jax.block_until_ready(out)
        return repeats * 2 * 1024**3 / (time.perf_counter() - started)

    return one_round


def run_bench_clip(args) -> int:
    import torch

    config, batch_size, steps = ClipConfig(), args.batch_size, args.steps
    train_config = TrainConfig(batch_size=batch_size)
    rng = np.random.default_rng(0)
    data_np = {
        "audio": rng.standard_normal((steps * batch_size, 527), np.float32),
        "video": rng.standard_normal((steps * batch_size, 512), np.float32),
    }
    print(
        f"machine: {platform.processor() or platform.machine()}, "
        f"{jax.devices()[0].device_kind}, jax {jax.__version__}, torch {torch.__version__} "
        f"({torch.get_num_threads()} threads)"
    )
    print(f"paper architecture, batch {batch_size}, {steps} steps a round, {args.rounds} rounds")
    contenders = {
        "jax": _jax_trainer(config, train_config, jax.device_put(data_np), steps),
        "torch": _torch_trainer(data_np, batch_size, steps, seed=0),
        "dot": _matmul_rate("jax"),
        "torch_mm": _matmul_rate("torch"),
    }
    contenders["torch"]()  # Warm-up round: allocator and thread pool start-up.
    rates = {name: [] for name in contenders}
    for _ in range(args.rounds):
        for name, one_round in contenders.items():
            rates[name].append(one_round())
    jax_rate = statistics.median(rates["jax"])
    torch_rate = statistics.median(rates["torch"])
    dot_flops = statistics.median(rates["dot"])
    torch_mm_flops = statistics.median(rates["torch_mm"])
    jax_flops = jax_rate / batch_size * clip_step_flops(config, batch_size)
    print(
        f"jax trainer:   {jax_rate:9.1f} samples/s  (rounds: "
        f"{', '.join(f'{r:.0f}' for r in rates['jax'])})"
    )
    print(
        f"torch eager:   {torch_rate:9.1f} samples/s  (rounds: "
        f"{', '.join(f'{r:.0f}' for r in rates['torch'])})"
    )
    print(f"speed-up jax/torch: {jax_rate / torch_rate:.2f}x  (target >= 1.2x)")
    print(f"jnp.dot 1024^3 fp32: {dot_flops / 1e9:.1f} GFLOP/s")
    print(
        f"jax step: {jax_flops / 1e9:.1f} GFLOP/s = {jax_flops / dot_flops:.1%} of jnp.dot "
        "(target >= 85%)"
    )
    torch_flops = torch_rate / batch_size * clip_step_flops(config, batch_size)
    print(
        f"torch.mm 1024^3 fp32: {torch_mm_flops / 1e9:.1f} GFLOP/s; torch step: "
        f"{torch_flops / 1e9:.1f} GFLOP/s = {torch_flops / torch_mm_flops:.1%} of torch.mm"
    )
    print(f"bound on jax/torch if jax ran at 100% of jnp.dot: {dot_flops / torch_flops:.2f}x")
    return 0
