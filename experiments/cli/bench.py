"""``steve-audio bench TARGET``: benchmarks that print figures, one sub-command each.

Each bench declares the options it reads (``BENCHES``), so argparse itself refuses one it
would ignore, and shows each default in its own ``--help``. An option is written once
(``OPTIONS``); a bench may give it another default or help.
"""

from experiments.cli.arguments import flag_of, positive_float, positive_int
from experiments.cli.settings_flags import add_setting_flag
from jaxclip.clip.run import CLIP_SETTINGS
from jaxclip.errors import UserInputError

ROUNDS = 3  # Alternating rounds of each contender: min, median and max need three.
# Every option a bench may read: its argparse keywords (its flag is its name's, flag_of).
OPTIONS = {
    "batch_size": {
        "type": positive_int,
        "default": CLIP_SETTINGS.default_values()["batch_size"],
        "help": "pairs per step",
    },
    "rounds": {
        "type": positive_int,
        "default": ROUNDS,
        "help": "alternating rounds of each contender",
    },
    "steps": {"type": positive_int, "help": "timed steps per round"},
    "seconds": {"type": positive_float, "default": 60.0, "help": "video length in seconds"},
    "size": {"choices": ("small", "full"), "default": "small"},
    "profile": {
        "action": "store_true",
        "help": "also print where one epoch's time goes, by kind of XLA operation",
    },
    "gigabytes": {
        "type": positive_float,
        "default": 4.0,
        "help": "size of the synthetic dataset",
    },
    "device": {"choices": ("cpu", "gpu", "cuda"), "default": None},
    "torch_bf16": {
        "action": "store_true",
        "help": "run the torch bf16-autocast peer even where a short product finds torch's "
        "bf16 products not native (on such a CPU its rounds take hours)",
    },
    "out": {
        "required": True,
        "help": "the folder for bench-gpu.txt (every figure) and bench-gpu.json (each "
        "command's exit status and seconds)",
    },
    "dry_run": {
        "action": "store_true",
        "help": "the same benches with tiny sizes on the CPU, to check the script",
    },
    "devices": {
        "type": positive_int,
        "default": None,
        "help": "with --device only: train on N devices and report the scaling from 1",
    },
    "search": {
        "choices": ("also", "only", "off"),
        "default": "also",
        "help": "the search row (a pruned and an unpruned Optuna search beside the same trials "
        "through train-clip): after the group tables, alone, or not at all",
    },
    "decode_workers": {
        "type": positive_int,
        "default": None,
        "help": "decode workers of the whole build, against 0 (default: the usable cores "
        "minus one, at least 1)",
    },
}
SETTINGS = ("precision", "matmul_precision")  # Options that are the training settings' own.
CLIP_DEVICE = (
    "report samples/s, torch on the same device and the paper recipe's projected wall time "
    "on this platform"
)
# Bench -> (its help, {option it reads: what it changes of the option}), in the order the
# help lists them.
BENCHES = {
    "clip": (
        "AV-CLIP training: JAX against torch eager (and torch bf16 autocast); with --device, "
        "a device report",
        {
            "batch_size": {},
            "rounds": {},
            "steps": {"default": 5},
            "precision": {},
            "matmul_precision": {},
            "profile": {},
            "device": {"help": CLIP_DEVICE},
            "torch_bf16": {},
            "devices": {},
        },
    ),
    "prior": (
        "CVAE prior training: JAX against torch's DataLoader loop",
        {
            "rounds": {},
            "steps": {"default": 20},
            "precision": {},
            "matmul_precision": {},
            "profile": {},
            "device": {"help": "where the torch peer runs, which must be JAX's platform too"},
        },
    ),
    "dataset": (
        "build-dataset's throughput and the hours a whole dataset takes",
        {
            "rounds": {},
            "seconds": {},
            "size": {"help": "the encoders' sizes"},
            "device": {"help": "where the encoders run (gpu and cuda both mean a CUDA GPU)"},
            "decode_workers": {},
        },
    ),
    "sweep": (
        "a group of AV-CLIP trials in one program against the same trials one after another",
        {
            "batch_size": {},
            "rounds": {},
            "steps": {"default": 3},
            "size": {
                "default": "full",
                "help": "small runs only the small configs, full the paper's too",
            },
            "precision": {},
            "search": {},
        },
    ),
    "stream": (
        "training from a memory-mapped dataset against the dataset on the device",
        {"batch_size": {}, "gigabytes": {}},
    ),
    "checksum": (
        "the CRC check of a DS/ shard against a plain read",
        {"rounds": {}, "gigabytes": {}},
    ),
    "gpu": (
        "the benches behind BENCHMARKS.md on one GPU, within a time budget",
        {"out": {}, "dry_run": {}},
    ),
    "inspect": ("inspect's report, with and without clips", {"rounds": {}}),
}
TARGETS = tuple(BENCHES)
# What ``bench clip --device`` (the device report) does not read, and what only it reads.
NOT_IN_DEVICE_REPORT = ("precision", "profile", "torch_bf16")


def register(subparsers) -> None:
    bench = subparsers.add_parser("bench", help="benchmarks that print figures")
    targets = bench.add_subparsers(
        dest="target", required=True, metavar="TARGET", help="which bench"
    )
    for name, (helptext, reads) in BENCHES.items():
        target = targets.add_parser(name, help=helptext, description=helptext)
        for option, changes in reads.items():
            _add_option(target, option, changes)
        target.set_defaults(handler=_run_bench)


def _add_option(parser, name: str, changes: dict) -> None:
    if name in SETTINGS:
        add_setting_flag(parser, CLIP_SETTINGS[name], CLIP_SETTINGS.default_values()[name])
        return
    parser.add_argument(flag_of(name), **{**OPTIONS[name], **changes})


def check_device_report(args) -> None:
    """``bench clip`` is two benches: with ``--device`` the device report, which reads neither
    the precision, the profile nor the bf16 peer; ``--devices`` belongs to it alone."""
    if args.target != "clip":
        return
    if args.device:
        defaults = [CLIP_SETTINGS.default_values()["precision"], False, False]
        values = [getattr(args, name) for name in NOT_IN_DEVICE_REPORT]
        typed = [
            name
            for name, value, default in zip(NOT_IN_DEVICE_REPORT, values, defaults, strict=True)
            if value != default
        ]
        if typed:
            flag = "--" + typed[0].replace("_", "-")
            raise UserInputError(f"bench clip --device does not use {flag}")
    elif args.devices is not None:
        raise UserInputError("bench clip uses --devices only with --device (the device report)")


def _run_bench(args) -> int:
    from experiments.bench.steal import cpu_times, steal_line

    check_device_report(args)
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
