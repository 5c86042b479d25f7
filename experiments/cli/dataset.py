"""Subcommands that build training data from gameplay video: build-dataset, merge-dataset,
encoders."""

import dataclasses
import sys

from experiments.cli.arguments import non_negative_float, non_negative_int, positive_int, seed
from jaxclip.data.dataset_dir import DONE, DUPLICATE, SKIPPED, STATUSES
from jaxclip.errors import UserInputError
from policy_bridge.media.video import RESIZES
from policy_bridge.media.windows import FRAME_SAMPLINGS

# Build options whose default lives here, not on BuildSettings: how the build runs, not what
# it builds.
RUN_DEFAULTS = {"batch_size": 64, "device": "auto", "num_shards": 1, "shard_index": 0}


def build_defaults() -> dict:
    """The default of every build option with one: BuildSettings' own, and RUN_DEFAULTS."""
    from policy_bridge.dataset.build import BuildSettings

    fields = dataclasses.fields(BuildSettings)
    return {field.name: field.default for field in fields} | RUN_DEFAULTS


def register(subparsers) -> None:
    default = build_defaults()
    build = subparsers.add_parser(
        "build-dataset", help="gameplay videos -> paired AST / MineCLIP window embeddings"
    )

    def defaulted(flag: str, text: str, **kind) -> None:
        """An option whose default is the build's own (``build_defaults``), shown in its help
        where ``{default}`` stands."""
        value = default[flag.removeprefix("--").replace("-", "_")]
        build.add_argument(flag, default=value, help=text.format(default=value), **kind)

    build.add_argument(
        "--videos", help="a directory of videos, or a text file of video paths (or --merge)"
    )
    build.add_argument(
        "--encoders", help="the original full avclip.pth: MineCLIP and AST from one file"
    )
    build.add_argument("--mineclip", help="MineCLIP's attn.pth (with --ast)")
    build.add_argument("--ast", help="AST: an HF directory or audioset_10_10_0.4593.pth")
    build.add_argument("--out", required=True, help="dataset directory DS/ (rerun to continue)")
    defaulted(
        "--skip-seconds",
        "seconds skipped at each video's start (the paper: 120, intros) (default: {default})",
        type=non_negative_float,
    )
    defaulted(
        "--overlap",
        "window overlap in [0, 0.96] (default: {default})",
        type=_overlap,
    )
    defaulted(
        "--frame-sampling",
        "which 16 of a window's 32 frames: floor, the authors' "
        "np.linspace(s, e - 1, 16, dtype=int) (0, 2, ..., 28, 31); stride, every second "
        "(default: {default})",
        choices=FRAME_SAMPLINGS,
    )
    defaulted(
        "--resize",
        "OpenCV filter to 160x256: linear (MineCLIP's and STEVE-1's INTER_LINEAR) or area "
        "(INTER_AREA, for sources above about 320x512) (default: {default})",
        choices=RESIZES,
    )
    defaulted(
        "--audio-stream",
        "which audio stream to pair, counting from 0 (default: {default}, the first)",
        type=non_negative_int,
    )
    defaulted(
        "--held-frame-seconds",
        "a gap between video frames up to this long holds the frame before it, as a player "
        "shows a variable frame rate; a longer gap is a hole, and the windows over it are "
        "dropped (default: {default}, a quarter of a window)",
        type=non_negative_float,
    )
    defaulted(
        "--batch-size",
        "windows per encoder call (default: {default})",
        type=positive_int,
    )
    defaulted(
        "--device",
        "where the encoders run; auto: cuda when torch sees one (default: {default})",
        choices=("auto", "cpu", "cuda"),
    )
    build.add_argument(
        "--autocast",
        action="store_true",
        help="run the encoders under torch.autocast: float16 on CUDA, bfloat16 on CPU (fast "
        "where the CPU has AMX, slow where it has not); outputs stay float32",
    )
    build.add_argument(
        "--decode-workers",
        type=non_negative_int,
        default=None,
        help="processes that decode videos while this one encodes; 0 decodes here (default: "
        "with --device cuda the usable cores minus one, on a CPU 0: the encoders use every core)",
    )
    build.add_argument(
        "--task-from-folder", action="store_true", help="label rows with the parent folder name"
    )
    defaulted(
        "--num-shards",
        "split the build over N processes (machines, array tasks); each builds the videos "
        "whose episode number is --shard-index mod N, with a manifest of its own "
        "(default: {default})",
        type=positive_int,
    )
    defaulted(
        "--shard-index",
        "which of the --num-shards processes this is, from 0 (default: {default})",
        type=non_negative_int,
    )
    build.add_argument(
        "--merge",
        nargs="+",
        metavar="DS",
        help="instead of building: join the shard builds in these DS/ directories into --out",
    )
    build.set_defaults(handler=run_build_dataset)

    merge = subparsers.add_parser(
        "merge-dataset", help="join the shards of a build split over processes into one DS/"
    )
    merge.add_argument("shards", nargs="+", metavar="DS", help="the shard builds' DS/ directories")
    merge.add_argument(
        "--out", required=True, help="the joined DS/ (one of the shards' own directories will do)"
    )
    merge.set_defaults(handler=run_merge_dataset)

    encoders = subparsers.add_parser(
        "encoders", help="random-init MineCLIP and AST files in the official layouts"
    )
    encoders.add_argument("action", choices=["random"], help="random: random-init weights")
    encoders.add_argument("--out", required=True, help="directory to write")
    encoders.add_argument(
        "--size",
        choices=("small", "full"),
        default="small",
        help="small: shrunk widths and depths; full: the real architectures",
    )
    encoders.add_argument("--seed", type=seed, default=0, help="seeds the random weights")
    encoders.set_defaults(handler=run_encoders)


def _overlap(text: str) -> float:
    import argparse

    value = non_negative_float(text)
    if value > 0.96:  # A hop shorter than two 32 fps ticks would repeat windows.
        raise argparse.ArgumentTypeError(f"must be in [0, 0.96], got {text}")
    return value


def run_build_dataset(args) -> int:
    from policy_bridge.dataset.build import BuildSettings, build_dataset
    from policy_bridge.dataset.decode import default_decode_workers
    from policy_bridge.dataset.encoders import load_dataset_encoders, pick_device
    from policy_bridge.dataset.manifest import Shard
    from policy_bridge.dataset.sources import collect_videos
    from policy_bridge.dataset.window_encoder import WindowEncoder, encoder_precision

    if not args.videos:
        raise UserInputError("build-dataset needs --videos (or --merge DS ... to join shards)")
    if args.shard_index >= args.num_shards:
        raise UserInputError(
            f"--shard-index {args.shard_index} is not below --num-shards {args.num_shards}"
        )
    shard = Shard(args.shard_index, args.num_shards) if args.num_shards > 1 else None
    videos = collect_videos(args.videos)  # Every listed file must exist before any work.
    device = pick_device(args.device)
    video_encoder, ast, identity = load_dataset_encoders(args.encoders, args.mineclip, args.ast)
    settings = BuildSettings(
        encoder_precision=encoder_precision(device, args.autocast),
        skip_seconds=args.skip_seconds,
        overlap=args.overlap,
        frame_sampling=args.frame_sampling,
        resize=args.resize,
        audio_stream=args.audio_stream,
        held_frame_seconds=args.held_frame_seconds,
        task_from_folder=args.task_from_folder,
    )
    encoder = WindowEncoder(
        video_encoder, ast, device=device, batch_size=args.batch_size, autocast=args.autocast
    )
    workers = args.decode_workers
    if workers is None:
        workers = default_decode_workers(device)
    report = build_dataset(videos, encoder, args.out, settings, identity, workers, shard)
    print(closing_line(args.out, report), file=sys.stderr)
    if shard:
        print(
            f"build-dataset: shard {shard.index} of {shard.count} done; once every shard is, "
            f"join them: steve-audio merge-dataset DS... --out {args.out}",
            file=sys.stderr,
        )
    return 0


# ``build-dataset --merge DS... --out DS``, the old spelling of ``merge-dataset DS... --out
# DS``: the entry point parses it as the new one (``OLD_SPELLINGS``), so argparse itself
# refuses a build option beside it, and the merge says once that it is the old spelling.
OLD_MERGE = ("build-dataset", "--merge", "merge-dataset")


def run_merge_dataset(args) -> int:
    if getattr(args, "old_spelling", False):
        print(
            "note: build-dataset --merge is the old spelling of steve-audio merge-dataset DS... "
            "--out DS",
            file=sys.stderr,
        )
    return merge_into(args.shards, args.out)


def merge_into(shards: list[str], out) -> int:
    from policy_bridge.dataset.merge import merge_datasets

    manifest = merge_datasets(shards, out)
    sources = manifest["sources"]
    built = sum(s["status"] == DONE for s in sources)
    print(
        f"merged {len(shards)} DS/ into {out}: {manifest['rows']} windows in {built} "
        f"shards from {len(sources)} videos",
        file=sys.stderr,
    )
    return 0


def closing_line(out, report) -> str:
    """Says what this run did: "wrote" only for shards it wrote, "checked" for those it
    verified."""
    sources = report.manifest["sources"]
    count = {status: sum(s["status"] == status for s in sources) for status in STATUSES}
    windows = sum(s.get("rows", 0) for s in sources)
    totals = f"{windows} windows in {count[DONE]} shards, {count[SKIPPED]} videos skipped" + (
        f", {count[DUPLICATE]} duplicates left out" if count[DUPLICATE] else ""
    )
    if not report.built and not report.rebuilt:
        return f"checked {out}: all {report.checked} shards intact, nothing to build ({totals})"
    rebuilt = len(report.rebuilt)
    again = f"; {rebuilt} missing or damaged shards built again" if rebuilt else ""
    verified = f"; {report.checked} finished shards checked intact" if report.checked else ""
    return f"wrote {out}: {totals} ({report.built} videos encoded now{again}{verified})"


def run_encoders(args) -> int:
    from policy_bridge.dataset.encoders import RANDOM_NOTICE, write_random_encoders

    paths = write_random_encoders(args.out, args.size, args.seed)
    print(RANDOM_NOTICE.strip(), file=sys.stderr)
    print(f"wrote {paths['mineclip']} and {paths['ast']}/", file=sys.stderr)
    return 0
