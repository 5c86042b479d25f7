"""``steve-audio bench``: benchmarks that print figures."""

from experiments.cli.arguments import (
    add_matmul_precision_argument,
    add_precision_argument,
    positive_float,
    positive_int,
)


def register(subparsers) -> None:
    bench = subparsers.add_parser("bench", help="benchmarks that print figures")
    bench.add_argument(
        "target",
        choices=["clip", "prior", "dataset", "sweep", "stream", "checksum"],
        help="which bench",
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


def _run_bench(args) -> int:
    if args.target == "sweep":
        from experiments.bench.sweep import run_bench_sweep
        from jaxclip.parallel.devices import split_cpu_into_devices

        split_cpu_into_devices()  # As the sweep command does; its single runs use one.

        args.steps = args.steps or 3
        return run_bench_sweep(args)
    if args.target == "checksum":
        from experiments.bench.checksum import run_bench_checksum

        return run_bench_checksum(args)
    if args.target == "stream":
        from experiments.bench.stream import run_bench_stream

        return run_bench_stream(args)
    if args.target == "dataset":
        from experiments.bench.dataset import run_bench_dataset

        return run_bench_dataset(args)
    if args.target == "clip" and args.device:
        from experiments.bench.device import run_device_report

        args.steps = args.steps or 5
        return run_device_report(args)
    if args.target == "clip":
        from experiments.bench.clip import run_bench_clip

        args.steps = args.steps or 5
        return run_bench_clip(args)
    from experiments.bench.prior import run_bench_prior

    args.steps = args.steps or 20
    return run_bench_prior(args)
