"""``steve-audio bench stream``: a memory-mapped dataset larger than the device budget,
streamed from the host (``--data-on host``) against the same rows held on the device.

A synthetic dataset of ``--gigabytes`` is written as ``audio.npy``/``video.npy`` (random
rows), then ``train-clip`` runs on it twice, each in its own process so that each peak RSS is
its own: ``--data-on host --device-data-budget 256MB`` and ``--data-on device``. Printed: the
steady-state (second) epoch's samples/s of each, their ratio and each process's peak RSS.

The peak is the process's own high-water mark (``VmHWM``), which it prints as it exits. Not
``ru_maxrss``: Linux carries a parent's high-water mark into a forked child through exec, and
this parent has just written the dataset, so every child would report at least that.
"""

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from jaxclip.data.pairs import AST_LOGITS_DIM, MINECLIP_DIM

ROW_BYTES = (AST_LOGITS_DIM + MINECLIP_DIM) * 4
BLOCK_ROWS = 65536


def write_dataset(folder: Path, rows: int) -> None:
    """Random float32 pairs written block by block, never whole in memory."""
    rng = np.random.default_rng(0)
    for key, dim in (("audio", AST_LOGITS_DIM), ("video", MINECLIP_DIM)):
        array = np.lib.format.open_memmap(folder / f"{key}.npy", "w+", np.float32, (rows, dim))
        for start in range(0, rows, BLOCK_ROWS):
            stop = min(start + BLOCK_ROWS, rows)
            array[start:stop] = rng.standard_normal((stop - start, dim), np.float32)
        array.flush()
        del array


# ``steve-audio`` as a user runs it, then its own peak RSS in KiB, as stderr's last line.
RUN_AND_REPORT_PEAK = """
import sys
from experiments.main import main
try:
    code = main(sys.argv[1:])
finally:
    with open("/proc/self/status") as status:
        peak = next(line.split()[1] for line in status if line.startswith("VmHWM:"))
    print(f"peak-rss-kib {peak}", file=sys.stderr)
sys.exit(code)
"""


def _train(data: Path, out: Path, extra: list[str], args) -> tuple[float, float]:
    """(steady-state samples/s, peak RSS in GiB) of one ``train-clip`` process."""
    command = [
        sys.executable, "-c", RUN_AND_REPORT_PEAK, "train-clip", "--train", str(data), "--out",
        str(out), "--epochs", "2", "--batch-size", str(args.batch_size), "--hidden-dim", "256",
        "--num-layers", "4", "--checkpoint-every", "1000", *extra,
    ]  # fmt: skip
    env = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"}
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    stderr = process.stderr.read().decode(errors="replace")
    if process.wait() != 0:
        raise SystemExit(f"train-clip {' '.join(extra)} failed:\n{stderr[-2000:]}")
    peak_kib = int(stderr.strip().splitlines()[-1].split()[-1])
    last = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    return last["samples_per_s"], peak_kib / 1024**2


def run_bench_stream(args) -> int:
    rows = int(args.gigabytes * 1024**3 // ROW_BYTES)
    with tempfile.TemporaryDirectory(prefix="steve-audio-stream-") as scratch:
        folder = Path(scratch)
        (folder / "data").mkdir()
        started = time.perf_counter()
        write_dataset(folder / "data", rows)
        print(
            f"bench stream: {rows:,} rows ({rows * ROW_BYTES / 1024**3:.2f} GiB) memory-mapped, "
            f"written in {time.perf_counter() - started:.0f} s; train-clip 256 x 4, batch "
            f"{args.batch_size}, 2 epochs, the second timed"
        )
        contenders = {
            "host, --device-data-budget 256MB": [
                "--data-on",
                "host",
                "--device-data-budget",
                "256MB",
            ],
            "device": ["--data-on", "device"],
        }
        results = {}
        for number, (name, extra) in enumerate(contenders.items()):
            results[name] = _train(folder / "data", folder / f"run{number}", extra, args)
            rate, rss = results[name]
            print(f"  {name:34s} {rate:9.0f} samples/s   peak RSS {rss:5.2f} GiB")
    (host_rate, host_rss), (device_rate, _) = results.values()
    print(f"host / device: {host_rate / device_rate:.2f}x  (target >= 0.9x)")
    print(f"host peak RSS: {host_rss:.2f} GiB  (target < 1.5 GB)")
    return 0
