"""``steve-audio bench clip --device gpu``: the AV-CLIP trainer on an accelerator.

Printed, on the chosen platform: samples/s of ``train-clip``'s run loop at each precision
(float32 at ``--matmul-precision``, and bf16), the torch baseline on the same device (float32
and bf16 autocast), the projected wall time of the paper's recipe (100 epochs of 303,174
pairs) for each, and with ``--devices N`` the JAX trainer's scaling from 1 to N devices.
The same code runs on CPU (``--device cpu``), which is how it is tested.
"""

import statistics

import jax
import numpy as np

from experiments.bench.timing import timed_run_epochs
from jaxclip.clip.config import ClipConfig
from jaxclip.errors import UserInputError
from jaxclip.train.config import TrainConfig
from policy_bridge.peers import torch_clip_trainer, torch_sees_cuda

PAPER_EPOCHS, PAPER_PAIRS = 100, 303_174


def _check_platform(platform: str) -> None:
    try:
        jax.devices(platform)
    except RuntimeError:
        raise UserInputError(f"--device {platform}: JAX sees no {platform} device here") from None
    if platform == "gpu" and not torch_sees_cuda():
        raise UserInputError("--device gpu: torch sees no CUDA device here")


def _jax_rate(config, train_config, data, steps, rounds, devices) -> float:
    from jaxclip.clip.run import ClipRun

    kind = ClipRun(config, train_config)
    one_round = timed_run_epochs(kind, data, devices=devices, data_on="device")
    return statistics.median(steps * train_config.batch_size / one_round() for _ in range(rounds))


def _torch_rate(data, batch_size, steps, rounds, device: str, autocast: bool) -> float:
    one_round = torch_clip_trainer(data, batch_size, steps, 0, autocast=autocast, device=device)
    one_round()  # Warm-up: kernels, allocator.
    return statistics.median(one_round() for _ in range(rounds))


def _hours(rate: float) -> str:
    return f"{PAPER_EPOCHS * PAPER_PAIRS / rate / 3600:.2f} h"


def run_device_report(args, config: ClipConfig | None = None) -> int:
    platform = "gpu" if args.device == "cuda" else args.device
    _check_platform(platform)
    config = config or ClipConfig()
    batch_size, steps = args.batch_size, args.steps
    rng = np.random.default_rng(0)
    data = {
        "audio": rng.standard_normal((steps * batch_size, 527), np.float32),
        "video": rng.standard_normal((steps * batch_size, 512), np.float32),
    }
    devices = args.devices or 1
    print(
        f"bench clip --device {platform}: {jax.devices(platform)[0].device_kind}, batch "
        f"{batch_size}, {steps} steps an epoch, {args.rounds} rounds, --matmul-precision "
        f"{args.matmul_precision}, {devices} device(s)"
    )
    print(f"  {'trainer':34s} {'samples/s':>10s}  paper recipe ({PAPER_EPOCHS} x {PAPER_PAIRS:,})")
    rates = {}
    for precision in ("float32", "bf16"):
        train_config = TrainConfig(
            batch_size=batch_size, precision=precision, matmul_precision=args.matmul_precision
        )
        name = f"jax {precision}"
        rates[name] = _jax_rate(config, train_config, data, steps, args.rounds, devices)
    device = "cuda" if platform == "gpu" else "cpu"
    if config == ClipConfig():  # torch's baseline is the paper's architecture only.
        rates["torch float32"] = _torch_rate(data, batch_size, steps, args.rounds, device, False)
        rates["torch bf16 autocast"] = _torch_rate(
            data, batch_size, steps, args.rounds, device, True
        )
    for name, rate in rates.items():
        print(f"  {name:34s} {rate:10.0f}  {_hours(rate)}")
    if devices > 1:
        train_config = TrainConfig(batch_size=batch_size, matmul_precision=args.matmul_precision)
        one = _jax_rate(config, train_config, data, steps, args.rounds, 1)
        print(
            f"  scaling, jax float32: 1 device {one:.0f} samples/s, {devices} devices "
            f"{rates['jax float32']:.0f} ({rates['jax float32'] / one:.2f}x)"
        )
    return 0
