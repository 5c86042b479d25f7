"""``steve-audio demo``: synthesise, train, evaluate and plot, end to end."""

from pathlib import Path

from experiments.cli.arguments import parse_command, positive_float


def register(subparsers) -> None:
    demo = subparsers.add_parser("demo", help="synthesise, train, evaluate and plot, end to end")
    demo.add_argument("--out", default="demo_out", help="output directory")
    demo.add_argument(
        "--minutes",
        type=positive_float,
        default=3.0,
        help="time budget of the AV-CLIP's training: the first epoch is timed and the run gets "
        "as many epochs as fit (at least 3; validation and the other stages come on top)",
    )
    demo.set_defaults(handler=_run_demo)


def _run_demo(args) -> int:
    from experiments.demo.run import run_demo

    return run_demo(Path(args.out), args.minutes, run_command)


def run_command(argv) -> None:
    """Runs the steve-audio command ``argv`` as a user who types it runs it: parsed with every
    default filled in, then handled by the command's own handler."""
    from experiments.cli import bridge, dataset, inspect, sweep

    def register(subparsers):
        for group in (bridge, dataset, inspect, sweep):
            group.register(subparsers)

    args = parse_command(register, argv)
    args.handler(args)
