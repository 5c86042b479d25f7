"""``steve-audio demo``: synthesise, train, evaluate and plot, end to end."""

from experiments.cli.arguments import positive_float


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

    return run_demo(args)
