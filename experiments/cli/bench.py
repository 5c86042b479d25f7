"""``steve-audio bench``: benchmarks that print figures."""

from experiments.cli.arguments import positive_float, positive_int
from experiments.cli.settings_flags import add_setting_flag
from jaxclip.clip.run import CLIP_SETTINGS
from jaxclip.errors import UserInputError

TARGETS = ("clip", "prior", "dataset", "sweep", "stream", "checksum", "gpu", "inspect")
DEVICE_REPORT = "clip --device"  # bench clip --device is a report of its own, with other options.
# Option -> the benches that read it. Options default to None in the parser, so one typed for a
# bench that would ignore it is refused, even when typed with its default value.
APPLIES = {
    "batch_size": {"clip", DEVICE_REPORT, "sweep", "stream"},
    "rounds": {"clip", DEVICE_REPORT, "prior", "sweep", "checksum", "dataset", "inspect"},
    "steps": {"clip", DEVICE_REPORT, "prior", "sweep"},
    "seconds": {"dataset"},
    "size": {"dataset", "sweep"},
    "precision": {"clip", "prior", "sweep"},
    "matmul_precision": {"clip", DEVICE_REPORT, "prior"},
    "profile": {"clip", "prior"},
    "gigabytes": {"stream", "checksum"},
    "device": {"clip", DEVICE_REPORT, "dataset", "prior"},
    "torch_bf16": {"clip"},
    "out": {"gpu"},
    "dry_run": {"gpu"},
    "devices": {DEVICE_REPORT},
    "decode_workers": {"dataset"},
}
DEFAULTS = {
    "batch_size": 1024,
    "rounds": 3,
    "seconds": 60.0,
    "size": "small",
    "precision": "float32",
    "matmul_precision": "highest",
    "gigabytes": 4.0,
}
BENCH_DEFAULTS = {"sweep": {"size": "full"}}  # Where a bench's default is not DEFAULTS'.
DEFAULT_STEPS = {"clip": 5, DEVICE_REPORT: 5, "prior": 20, "sweep": 3}


def _benches(dest: str) -> str:
    return ", ".join(sorted(APPLIES[dest]))


def register(subparsers) -> None:
    bench = subparsers.add_parser("bench", help="benchmarks that print figures")
    bench.add_argument("target", choices=TARGETS, help="which bench")
    bench.add_argument(
        "--batch-size",
        type=positive_int,
        help=f"pairs per step; the prior uses the original's 2048 ({_benches('batch_size')}; "
        f"default: {DEFAULTS['batch_size']})",
    )
    bench.add_argument(
        "--rounds",
        type=positive_int,
        help=f"alternating rounds of each contender ({_benches('rounds')}; "
        f"default: {DEFAULTS['rounds']})",
    )
    bench.add_argument(
        "--steps",
        type=positive_int,
        help="timed steps per round (default: "
        + ", ".join(f"{name} {steps}" for name, steps in DEFAULT_STEPS.items())
        + ")",
    )
    bench.add_argument(
        "--seconds",
        type=positive_float,
        help=f"video length in seconds (dataset; default: {DEFAULTS['seconds']:g})",
    )
    bench.add_argument(
        "--size",
        choices=("small", "full"),
        help="dataset: the encoders' sizes, small unless given; sweep: small runs only the "
        "small configs, full (what it runs unless given) the paper's too",
    )
    for name in ("precision", "matmul_precision"):
        add_setting_flag(bench, CLIP_SETTINGS[name], default=None)
    bench.add_argument(
        "--profile",
        action="store_true",
        help="also print where one epoch's time goes, by kind of XLA operation "
        f"({_benches('profile')})",
    )
    bench.add_argument(
        "--gigabytes",
        type=positive_float,
        help=f"size of the synthetic dataset ({_benches('gigabytes')}; "
        f"default: {DEFAULTS['gigabytes']:g})",
    )
    bench.add_argument(
        "--device",
        choices=("cpu", "gpu", "cuda"),
        default=None,
        help="clip: report samples/s, torch on the same device and the paper recipe's "
        "projected wall time on this platform; prior: where the torch peer runs, which must "
        "be JAX's platform too; dataset: where the encoders run (gpu and cuda both mean a "
        "CUDA GPU)",
    )
    bench.add_argument(
        "--torch-bf16",
        action="store_true",
        help="clip: run the torch bf16-autocast peer even where a short product finds torch's "
        "bf16 products not native (on such a CPU its rounds take hours)",
    )
    bench.add_argument(
        "--out",
        help="gpu: the folder for bench-gpu.txt (every figure) and bench-gpu.json (each "
        "command's exit status and seconds)",
    )
    bench.add_argument(
        "--dry-run",
        action="store_true",
        help="gpu: the same benches with tiny sizes on the CPU, to check the script",
    )
    bench.add_argument(
        "--devices",
        type=positive_int,
        default=None,
        help="clip --device only: train on N devices and report the scaling from 1",
    )
    bench.add_argument(
        "--decode-workers",
        type=positive_int,
        default=None,
        help="dataset: decode workers of the whole build, against 0 (default: the usable "
        "cores minus one, at least 1)",
    )
    bench.set_defaults(handler=_run_bench)


def check_bench_options(args) -> None:
    """Refuses an option the chosen bench would ignore, then fills in the defaults."""
    bench = DEVICE_REPORT if args.target == "clip" and args.device else args.target
    for dest, benches in APPLIES.items():
        if getattr(args, dest) not in (None, False) and bench not in benches:
            raise UserInputError(
                f"bench {bench} does not use --{dest.replace('_', '-')} "
                f"(it applies to: {_benches(dest)})"
            )
    for dest, value in {**DEFAULTS, **BENCH_DEFAULTS.get(bench, {})}.items():
        if getattr(args, dest) is None:
            setattr(args, dest, value)
    args.steps = args.steps or DEFAULT_STEPS.get(bench)


def _run_bench(args) -> int:
    from experiments.bench.steal import cpu_times, steal_line

    check_bench_options(args)
    before = cpu_times()
    code = _bench(args)
    line = steal_line(before, cpu_times())
    if line:
        print(line)
    return code


def _bench(args) -> int:
    if args.target == "sweep":
        from experiments.bench.sweep import run_bench_sweep
        from jaxclip.parallel.devices import split_cpu_into_devices

        split_cpu_into_devices()  # As the sweep command does; its single runs use one.
        return run_bench_sweep(args)
    if args.target == "gpu":
        from experiments.bench.gpu import run_gpu_bench

        if not args.out:
            raise UserInputError("bench gpu needs --out, the folder for its figures")
        return run_gpu_bench(args)
    if args.target == "checksum":
        from experiments.bench.checksum import run_bench_checksum

        return run_bench_checksum(args)
    if args.target == "stream":
        from experiments.bench.stream import run_bench_stream

        return run_bench_stream(args)
    if args.target == "inspect":
        from experiments.bench.inspect import run_bench_inspect

        return run_bench_inspect(args)
    if args.target == "dataset":
        from experiments.bench.dataset import run_bench_dataset

        return run_bench_dataset(args)
    if args.target == "clip" and args.device:
        from experiments.bench.device import run_device_report

        return run_device_report(args)
    if args.target == "clip":
        from experiments.bench.clip import run_bench_clip

        return run_bench_clip(args)
    from experiments.bench.prior import run_bench_prior

    return run_bench_prior(args)
