"""``steve-audio sweep``: a grid of configs or an Optuna search, each group of equal shapes one
compiled program; ``steve-audio sweep-results``: a sweep's ranked table at any time."""

from experiments.cli.arguments import add_tensorboard_argument, positive_int
from experiments.cli.settings_flags import add_setting_flag
from experiments.sweep.spec import DEFAULT_MAX_TRIALS
from experiments.sweep.study import DEFAULT_TAKEOVER_SECONDS
from jaxclip.clip.run import CLIP_SETTINGS


def register(subparsers) -> None:
    sweep = subparsers.add_parser(
        "sweep", help="train a grid of configs, each group of equal shapes as one compiled program"
    )
    sweep.add_argument(
        "spec", help="SPEC.toml: kind, train, val, base settings, [grid] and [zip], or [search]"
    )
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
    # Every trial's precision at once, over the spec's; the spec holds the other settings.
    add_setting_flag(sweep, CLIP_SETTINGS["precision"], default=None)
    add_study_arguments(sweep)
    sweep.add_argument(
        "--takeover-after",
        type=positive_int,
        default=DEFAULT_TAKEOVER_SECONDS,
        metavar="SECONDS",
        help="a search's trial whose process died (no heartbeat on a database; a free claim "
        f"on a journal file) is taken over after this long (default: {DEFAULT_TAKEOVER_SECONDS})",
    )
    add_tensorboard_argument(sweep)
    sweep.set_defaults(handler=_run_sweep)
    results = subparsers.add_parser(
        "sweep-results",
        help="print a sweep's ranked results (running or finished) and write its tables",
    )
    results.add_argument("sweep", help="SWEEP directory")
    add_study_arguments(results)
    results.set_defaults(handler=_sweep_results)


def add_study_arguments(parser) -> None:
    parser.add_argument(
        "--storage",
        default=None,
        help="where a search's Optuna study lives: a journal file (PATH.log, for a shared "
        "filesystem) or a database URL (sqlite:///..., postgresql://..., mysql://...); "
        "default: an embedded store in the sweep directory",
    )
    parser.add_argument(
        "--study", default=None, help="the study's name (default: the sweep directory's name)"
    )


def _run_sweep(args) -> int:
    from experiments.sweep.run import run_sweep
    from jaxclip.parallel.devices import split_cpu_into_devices

    split_cpu_into_devices(args.cpu_devices)  # Before the sweep's first JAX operation.
    return run_sweep(args)


def _sweep_results(args) -> int:
    from experiments.sweep.run import sweep_results

    return sweep_results(args)
