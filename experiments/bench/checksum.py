"""``steve-audio bench checksum``: what checking a ``DS/`` costs before ``train-clip`` maps it.

A shard of ``--gigabytes`` random rows is written as ``build-dataset`` writes shards, then read
``--rounds`` times by ``verify_npz`` (every member against its zip CRC-32) and, as the peer, by
a plain sequential read of the same file with no checksum. Both read from the page cache
(the file was just written), so the figures are the CPU's cost; a cold disk adds its own
read time to both.
"""

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from jaxclip.data.arrays import verify_npz
from jaxclip.data.pairs import AST_LOGITS_DIM, MINECLIP_DIM
from jaxclip.fileio import save_npz_atomic

ROW_BYTES = (AST_LOGITS_DIM + MINECLIP_DIM) * 4
PAPER_ROWS = 600 * 3600 * 4  # 600 hours of windows every 0.25 s.


def plain_read(path: Path, chunk: int = 1 << 24) -> None:
    with open(path, "rb") as handle:
        while handle.read(chunk):
            pass


def run_bench_checksum(args) -> int:
    rows = int(args.gigabytes * 2**30 // ROW_BYTES)
    with tempfile.TemporaryDirectory(prefix="steve-audio-bench-") as scratch:
        path = Path(scratch) / "00000.npz"
        rng = np.random.default_rng(0)
        save_npz_atomic(
            path,
            {
                "audio": rng.standard_normal((rows, AST_LOGITS_DIM), np.float32),
                "video": rng.standard_normal((rows, MINECLIP_DIM), np.float32),
            },
        )
        size = path.stat().st_size
        rates = {"verify_npz (CRC-32)": [], "plain read": []}
        for _ in range(args.rounds):  # Alternating, so drift in the host hits both alike.
            for name, read in (("verify_npz (CRC-32)", verify_npz), ("plain read", plain_read)):
                started = time.perf_counter()
                read(path)
                rates[name].append(size / 2**30 / (time.perf_counter() - started))
    print(f"bench checksum: a {size / 2**30:.2f} GiB shard, {args.rounds} rounds, page cache")
    print("  reader                GiB/s min / median / max")
    for name, values in rates.items():
        print(
            f"  {name:<21} {min(values):.2f} / {statistics.median(values):.2f} / {max(values):.2f}"
        )
    paper = PAPER_ROWS * ROW_BYTES / 2**30
    seconds = paper / statistics.median(rates["verify_npz (CRC-32)"])
    print(f"  the paper's 600 hours ({paper:.1f} GiB of rows): about {seconds:.0f} s of checking")
    return 0
