"""``steve-audio inspect``: a report of goals against the dataset's own windows."""

import sys

from experiments.cli.arguments import array_input_help, bounded_int, positive_int


def _strip_frames(text: str) -> int:
    return bounded_int(text, 1, 16, "a frame count of a window's 16")


def register(subparsers) -> None:
    inspect = subparsers.add_parser(
        "inspect",
        help="see what goals ask for: their nearest dataset windows, shown as frames, and how "
        "alike the prompts' goals are (an HTML report)",
    )
    inspect.add_argument("--goals", required=True, help="goals.npz from `goal`: goal (M, 512)")
    inspect.add_argument(
        "--data",
        required=True,
        help=array_input_help(
            "the windows to compare with: video (N, 512), with episode and start_s for frames"
        ),
    )
    inspect.add_argument("--out", required=True, help="report folder: index.html, summary.json")
    inspect.add_argument("--top-k", type=positive_int, default=8, help="windows shown per goal")
    inspect.add_argument(
        "--videos-root",
        help="the --videos that built the rows (a folder or a list file), for frames of rows "
        "that are not a DS/, or of a DS/ whose videos moved; episodes are numbered as "
        "build-dataset numbers them",
    )
    inspect.add_argument(
        "--no-frames", action="store_true", help="no strips of frames: numbers and plots only"
    )
    inspect.add_argument(
        "--strip-frames", type=_strip_frames, default=4, help="frames shown of each window's 16"
    )
    inspect.add_argument(
        "--raw-ranking",
        action="store_true",
        help="show each goal's top windows as ranked, neighbours of one moment included "
        "(default: one window a moment)",
    )
    inspect.add_argument(
        "--no-clips",
        action="store_true",
        help="no playable clip (frames and audio) of each window: a smaller report",
    )
    inspect.set_defaults(handler=run_inspect)


def run_inspect(args) -> int:
    from policy_bridge.inspect.report import check_inputs, write_report
    from policy_bridge.inspect.rows import load_window_rows
    from policy_bridge.rollout.run import load_goals

    goals = load_goals(args.goals)
    rows = load_window_rows(args.data, args.videos_root, frames=not args.no_frames)
    check_inputs(goals, rows, args.top_k, args.goals, args.data)
    sources = {"goals_file": str(args.goals), "data": str(args.data)}
    summary = write_report(
        goals,
        rows,
        args.out,
        args.top_k,
        sources,
        args.strip_frames,
        raw=args.raw_ranking,
        clips=not args.no_clips,
    )
    for warning in summary["warnings"]:
        print(f"warning: {warning}", file=sys.stderr)
    shown = [n for goal in summary["goals"] for n in goal["neighbours"]]
    missing = [n for n in shown if n.get("video") is None and n["episode"] is not None]
    if missing and args.videos_root is None and rows.has_frames:
        print(
            f"warning: {len(missing)} of {len(shown)} windows have no strip because their "
            "videos are not where the build found them: give --videos-root, the folder or "
            "list of the videos as they are now (they are matched by content)",
            file=sys.stderr,
        )
    for group in summary["collapsed"]:
        print(
            f"warning: {len(group['goals'])} goals collapse into one (cosines of "
            f"{group['min_cosine']:.4f} or more between them: {', '.join(group['labels'][:6])}"
            f"{' …' if len(group['labels']) > 6 else ''}): the policy is asked for the same "
            "thing by each",
            file=sys.stderr,
        )
    print(
        f"wrote {args.out}: index.html, summary.json ({len(goals['goal'])} goals, top "
        f"{args.top_k} of {len(rows)} windows)",
        file=sys.stderr,
    )
    return 0
