"""Subcommands that compose the packages: demo and bench."""

from experiments.sweep_spec import DEFAULT_MAX_TRIALS
from jaxclip.arguments import (
    add_matmul_precision_argument,
    add_precision_argument,
    positive_float,
    positive_int,
)


def register(subparsers) -> None:
    demo = subparsers.add_parser("demo", help="synthesise, train, evaluate and plot, end to end")
    demo.add_argument("--out", default="demo_out", help="output directory")
    demo.add_argument(
        "--minutes",
        type=positive_float,
        default=3.0,
        help="rough CPU time budget of the AV-CLIP training",
    )
    demo.set_defaults(handler=_run_demo)

    sweep = subparsers.add_parser(
        "sweep", help="train a grid of configs, each group of equal shapes as one compiled program"
    )
    sweep.add_argument("spec", help="SPEC.toml: kind, train, val, base settings, [grid], [zip]")
    sweep.add_argument("--out", required=True, help="sweep directory")
    sweep.add_argument("--resume", action="store_true", help="continue a killed sweep")
    sweep.add_argument(
        "--max-parallel",
        type=positive_int,
        default=None,
        help="train at most K trials of a group at once (memory); default: the whole group",
    )
    sweep.add_argument(
        "--cpu-devices",
        type=positive_int,
        default=None,
        help="on CPU, split the host into N devices that train a group's trials concurrently "
        "(default: one per usable core; 1 keeps a single device)",
    )
    sweep.add_argument(
        "--max-trials",
        type=positive_int,
        default=DEFAULT_MAX_TRIALS,
        help=f"refuse a spec of more trials than this (default: {DEFAULT_MAX_TRIALS:,})",
    )
    add_precision_argument(sweep, default=None)
    sweep.set_defaults(handler=_run_sweep)

    bench = subparsers.add_parser("bench", help="benchmarks that print figures")
    bench.add_argument(
        "target", choices=["clip", "prior", "dataset", "sweep", "stream", "checksum"]
    )
    bench.add_argument(
        "--batch-size",
        type=positive_int,
        default=1024,
        help="clip only; the prior uses the original's 2048",
    )
    bench.add_argument(
        "--rounds", type=positive_int, default=3, help="alternating rounds of each contender"
    )
    bench.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="timed steps per round (default: clip 5, prior 20)",
    )
    bench.add_argument(
        "--seconds", type=positive_float, default=60.0, help="dataset only: video length"
    )
    bench.add_argument(
        "--size", choices=("small", "full"), default="small", help="dataset only: encoder sizes"
    )
    add_precision_argument(bench)
    add_matmul_precision_argument(bench)
    bench.add_argument(
        "--profile",
        action="store_true",
        help="clip and prior: also print where one epoch's time goes, by kind of XLA operation",
    )
    bench.add_argument(
        "--gigabytes",
        type=positive_float,
        default=4.0,
        help="stream and checksum only: size of the synthetic dataset (default: 4)",
    )
    bench.add_argument(
        "--device",
        choices=("cpu", "gpu"),
        default=None,
        help="clip only: report samples/s, torch on the same device and the paper recipe's "
        "projected wall time on this platform (gpu: a CUDA machine)",
    )
    bench.add_argument(
        "--devices",
        type=positive_int,
        default=None,
        help="clip --device only: train on N devices and report the scaling from 1",
    )
    bench.set_defaults(handler=_run_bench)


def _run_demo(args) -> int:
    from experiments.demo import run_demo

    return run_demo(args)


def _run_sweep(args) -> int:
    from experiments.sweep import run_sweep
    from jaxclip.devices import split_cpu_into_devices

    split_cpu_into_devices(args.cpu_devices)  # Before the sweep's first JAX operation.
    return run_sweep(args)


def _run_bench(args) -> int:
    if args.target == "sweep":
        from experiments.bench_sweep import run_bench_sweep
        from jaxclip.devices import split_cpu_into_devices

        split_cpu_into_devices()  # As the sweep command does; its single runs use one.

        args.steps = args.steps or 3
        return run_bench_sweep(args)
    if args.target == "checksum":
        from experiments.bench_checksum import run_bench_checksum

        return run_bench_checksum(args)
    if args.target == "stream":
        from experiments.bench_stream import run_bench_stream

        return run_bench_stream(args)
    if args.target == "dataset":
        from experiments.bench_dataset import run_bench_dataset

        return run_bench_dataset(args)
    if args.target == "clip" and args.device:
        from experiments.bench_device import run_device_report

        args.steps = args.steps or 5
        return run_device_report(args)
    if args.target == "clip":
        from experiments.bench_clip import run_bench_clip

        args.steps = args.steps or 5
        return run_bench_clip(args)
    from experiments.bench_prior import run_bench_prior

    args.steps = args.steps or 20
    return run_bench_prior(args)
