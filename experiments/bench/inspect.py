"""``steve-audio bench inspect``: a report of 100 goals against 100,000 windows with frames
and clips, timed end to end over rounds, with its stages apart, beside the same report
without clips and the peer for the per-goal picture (a matplotlib histogram per goal, as a
report of PNG figures draws it, against the inline SVG the pages carry).

The rows are random embeddings placed on 20 synthetic 12-second videos (a window every
0.25 s, each window carrying many rows), so every goal's neighbours need frames; the goals
sit near random rows, so their neighbours spread over the videos as a real search's do."""

import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments.bench.timing import spread

GOALS, ROWS, VIDEOS, VIDEO_SECONDS, DIM = 100, 100_000, 20, 12.0, 512


def _world(root: Path, rows: int, goals: int, videos: int):
    from experiments.synthetic_video import write_video
    from jaxclip.fileio import save_npz_atomic

    folder = root / "videos"
    folder.mkdir()
    for number in range(videos):
        write_video(folder / f"v{number:02d}.mkv", VIDEO_SECONDS, seed=number,
                    audio_codec="pcm_s16le", size=(160, 256))  # fmt: skip
    rng = np.random.default_rng(0)
    video = rng.normal(size=(rows, DIM)).astype(np.float32)
    starts = np.arange(0.0, VIDEO_SECONDS - 1.0, 0.25)
    tasks = np.array([f"task{n % 12}" for n in range(videos)])
    episode = rng.integers(0, videos, rows)
    save_npz_atomic(
        root / "rows.npz",
        {
            "video": video,
            "audio": np.zeros((rows, 1), np.float32),
            "episode": episode,
            "start_s": rng.choice(starts, rows).astype(np.float32),
            "task": tasks[episode],
        },
    )
    near = video[rng.choice(rows, goals, replace=False)] + 0.3 * rng.normal(size=(goals, DIM))
    save_npz_atomic(
        root / "goals.npz",
        {
            "goal": near.astype(np.float32),
            "task": np.array([f"task{n % 12}" for n in range(goals)]),
            "modality": np.array(["visual"] * goals),
        },
    )
    return root / "goals.npz", root / "rows.npz", folder


def _report(goals_path, rows_path, videos, out: Path, clips: bool) -> dict:
    from policy_bridge.inspect.report import check_inputs, write_report
    from policy_bridge.inspect.rows import load_window_rows
    from policy_bridge.rollout.run import load_goals

    started = time.perf_counter()
    goals = load_goals(goals_path)
    rows = load_window_rows(rows_path, videos)
    check_inputs(goals, rows, 8, goals_path, rows_path)
    summary = write_report(goals, rows, out, 8, {}, clips=clips)
    seconds = time.perf_counter() - started
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    windows = len({n["row"] for g in summary["goals"] for n in g["neighbours"] if n["strip"]})
    return {"seconds": seconds, "bytes": size, "windows": windows}


def _histograms(summary_goals: int, rounds_counts) -> tuple[float, float]:
    """(seconds for the SVG of every goal, for a matplotlib PNG of every goal)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from policy_bridge.inspect.histogram_svg import histogram_svg
    from policy_bridge.inspect.neighbours import HISTOGRAM_BINS

    counts, marks = rounds_counts
    started = time.perf_counter()
    for _ in range(summary_goals):
        histogram_svg(counts, marks, "goal")
    svg = time.perf_counter() - started
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        for number in range(summary_goals):
            figure, axis = plt.subplots(figsize=(5.2, 2.2))
            axis.stairs(counts, HISTOGRAM_BINS, fill=True)
            for value in marks:
                axis.axvline(value, color="C3")
            axis.set_yscale("symlog", linthresh=1)
            figure.tight_layout()
            figure.savefig(Path(folder) / f"{number}.png", dpi=100)
            plt.close(figure)
    return svg, time.perf_counter() - started


def run_bench_inspect(args) -> int:
    rounds = args.rounds or 3
    work = Path(tempfile.mkdtemp(prefix="bench-inspect."))
    try:
        print(f"bench inspect: {GOALS} goals, {ROWS:,} rows on {VIDEOS} videos, top 8 moments")
        goals_path, rows_path, videos = _world(work, ROWS, GOALS, VIDEOS)
        figures = {"clips": [], "no clips": []}
        svg, png = [], []
        rng = np.random.default_rng(1)
        counts = rng.integers(0, 2000, 400)
        for number in range(rounds):
            for name, clips in (("clips", True), ("no clips", False)):
                out = work / f"r{number}_{name.replace(' ', '_')}"
                figures[name].append(_report(goals_path, rows_path, videos, out, clips))
                shutil.rmtree(out)
            seconds = _histograms(GOALS, (counts, rng.uniform(0.1, 0.3, 8)))
            svg.append(seconds[0])
            png.append(seconds[1])
        print(f"rounds: {rounds}; min–median–max")
        for name, runs in figures.items():
            seconds = [run["seconds"] for run in runs]
            per_goal = statistics.median(run["bytes"] for run in runs) / GOALS / 1e3
            print(
                f"  report, {name:>8}: {spread(seconds, '.1f')} s; "
                f"{runs[0]['windows']} windows drawn; {per_goal:.0f} kB a goal"
            )
        print(
            f"  {GOALS} histograms: inline SVG {spread([s * 1e3 for s in svg], '.0f')} ms, "
            f"matplotlib PNG (peer) {spread(png, '.1f')} s"
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0
