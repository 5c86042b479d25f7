"""``steve-audio bench prior``: the JAX prior trainer against the original-style torch loop.

The JAX trainer is timed as a user runs it: ``train-prior``'s run loop (no ``--val``, so
``best`` follows the training loss) in steady-state epochs, its per-epoch bookkeeping
included, at ``--precision``. The torch loop is written like the original script: a
DataLoader over a TensorDataset with ``shuffle=True``, run with ``num_workers=2`` and with
``num_workers=0``, AdamW, and the CVAE of ``policy_bridge.models.torch_prior``. Contenders alternate
round by round.
"""

import dataclasses
import statistics
import warnings
from collections.abc import Callable

import jax
import numpy as np

from experiments.bench.breakdown import breakdown_lines, products_program, seconds_of
from experiments.bench.profile import print_epoch_profile
from experiments.bench.timing import spread, timed_run_epochs
from experiments.bench.work import Measures, peak_line, work_line
from jaxclip.train.cpu_layout import row_groups_for, row_slices
from jaxclip.train.runners import make_epoch
from policy_bridge.peers import torch_description, torch_prior_epoch
from prior.config import PriorConfig, PriorObjective, default_prior_train_config
from prior.training import PriorRun, prior_layers, prior_step_flops


def _jax_epoch(data, train_config):
    """``train-prior``'s own run loop (``train_run``), resumed for a few epochs a round."""
    return timed_run_epochs(PriorRun(PriorConfig(), PriorObjective(), train_config), data)


def torch_device(device: str | None) -> str:
    """The torch peer's device: ``--device``'s, which must be JAX's platform too (the JAX
    trainer runs on JAX's default device), or JAX's platform by default."""
    from jaxclip.errors import UserInputError
    from policy_bridge.peers import torch_sees_cuda

    platform = jax.default_backend()
    wanted = {"gpu": "gpu", "cuda": "gpu", "cpu": "cpu", None: platform}[device]
    if wanted != platform:
        raise UserInputError(
            f"--device {device}: JAX runs on {platform} here; the two trainers must share a "
            "device (JAX_PLATFORMS picks JAX's)"
        )
    if platform == "gpu" and not torch_sees_cuda():
        raise UserInputError("bench prior on a GPU: torch sees no CUDA device here")
    return "cuda" if platform == "gpu" else "cpu"


def _breakdown_rounds(
    kind, data, steps: int, program=products_program, seconds=seconds_of
) -> tuple[Callable, Callable]:
    """The breakdown's two timings, each a function that runs ``steps`` steps and returns
    their seconds (``seconds(call)`` times one call): the step's products alone (``program``
    builds them), on the row slices the step runs side by side
    (``jaxclip.train.cpu_layout.row_groups_for``), and the compiled epoch."""
    train_config = kind.train_config
    slices = [stop - start for start, stop in row_slices(train_config.batch_size, row_groups_for())]
    run, operands = program(
        prior_layers(kind.config),
        slices,
        train_config.precision,
        train_config.matmul_precision,
    )
    device_data = jax.device_put(data)
    held = {"state": kind.init_state()}
    epoch = make_epoch(kind).compile_for(held["state"], device_data)

    def one_epoch():
        held["state"], metrics = epoch(held["state"], device_data)
        return metrics

    def products() -> float:
        return sum(seconds(lambda: run(operands)) for _ in range(steps))

    return products, lambda: seconds(one_epoch)


PRIOR_MEASURES = Measures(
    jax=_jax_epoch, torch=torch_prior_epoch, breakdown_rounds=_breakdown_rounds
)


def run_bench_prior(args, measures: Measures = PRIOR_MEASURES) -> int:
    device = torch_device(args.device)
    train_config = dataclasses.replace(
        default_prior_train_config(),
        precision=args.precision,
        matmul_precision=args.matmul_precision,
    )
    batch_size = train_config.batch_size
    rows = args.steps * batch_size
    rng = np.random.default_rng(0)
    data = {
        "audio": rng.standard_normal((rows, 512), np.float32),
        "video": rng.standard_normal((rows, 512), np.float32),
    }
    print(
        f"prior 512/256/256, batch {batch_size}, {rows} rows ({args.steps} steps) an epoch, "
        f"{args.rounds} rounds, jax --precision {args.precision} --matmul-precision "
        f"{args.matmul_precision}; jax {jax.__version__}, "
        f"{torch_description()}, on {device}"
    )
    kind = PriorRun(PriorConfig(), PriorObjective(), train_config)
    contenders = {
        f"jax {args.precision} (train-prior)": measures.jax(data, train_config),
        "torch DataLoader num_workers=2": measures.torch(data, batch_size, 2, device),
        "torch DataLoader num_workers=0": measures.torch(data, batch_size, 0, device),
    }
    # The breakdown's two timings alternate with the contenders in the same rounds, so the
    # host's state (another tenant's load, above all) is the same for all of them.
    rounds = measures.breakdown_rounds(kind, data, args.steps)
    parts = dict(zip(("products", "epoch"), rounds, strict=True))
    # The original's DataLoader forks its workers; they only touch torch tensors, never JAX,
    # so JAX's warning about forking a multithreaded process does not apply here.
    warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
    timed = {**contenders, **parts}
    for one_round in timed.values():
        one_round()  # Warm-up: compilation, allocator, worker start-up paths.
    every = {name: [] for name in timed}
    for _ in range(args.rounds):
        for name, one_round in timed.items():
            every[name].append(one_round())
    seconds = {name: every[name] for name in contenders}
    rates = {name: rows / statistics.median(times) for name, times in seconds.items()}
    jax_rate = next(iter(rates.values()))
    for name, times in seconds.items():
        print(f"{name:34s} {spread([rows / t for t in times])} samples/s")
    names = list(rates)
    targets = {"float32": ("2x", "1.2x"), "bf16": ("3x", None)}[args.precision]
    for name, target in zip(names[1:], targets, strict=True):
        wanted = f"  (target >= {target})" if target else ""
        workers = name.removeprefix("torch DataLoader ")
        print(f"jax / {workers}: {jax_rate / rates[name]:.2f}x{wanted}")
    step_flops = prior_step_flops(PriorConfig(), batch_size)
    print(
        f"work of a step, from the layer shapes (products: forward and backward): "
        f"{step_flops / 1e9:.3f} GFLOP"
    )
    peaks = {p: measures.host_peak(p, device) for p in dict.fromkeys(("float32", args.precision))}
    for name, peak in peaks.items():
        print(peak_line(name, peak))
    for name, rate in rates.items():
        peak = peaks[args.precision if name.startswith("jax") else "float32"]
        print(work_line(name, step_flops, rate / batch_size, peak))
    products_s, epoch_s = (statistics.median(every[name]) / args.steps for name in parts)
    loop_s = batch_size / jax_rate
    for line in breakdown_lines(products_s, epoch_s, loop_s, step_flops, peaks[args.precision]):
        print(line)
    if args.profile:
        print_epoch_profile(
            f"jax {args.precision} epoch",
            make_epoch(kind),
            kind.init_state(),
            jax.device_put(data),
            args.steps,
        )
    return 0
