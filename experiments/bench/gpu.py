"""``steve-audio bench gpu`` (``make bench-gpu``): the benches behind BENCHMARKS.md, on one
CUDA GPU, in one call.

Each bench runs as its own ``steve-audio bench`` process, JAX and its torch peer on the same
GPU: ``clip --device cuda`` (float32 and bf16, torch float32 and bf16 autocast), ``prior
--device cuda``, ``sweep`` and ``dataset --device cuda --size full``. Each has a time limit,
and all of them together fit ``TOTAL_SECONDS``; a bench that fails or runs out of time is
recorded as such and the next one runs. Everything a bench prints goes to
``OUT/bench-gpu.txt``, with the machine it ran on; ``OUT/bench-gpu.json`` has each command,
its exit status and seconds.

``bench gpu --dry-run`` runs the same benches with tiny sizes on the CPU (``--device cpu``): how the
script is tested where no GPU is.
"""

import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from jaxclip.fileio import write_json_atomic

TOTAL_SECONDS = 480  # The lent machine's 8 minutes for the whole call.
SETUP_SECONDS = 40  # Its start-up: the wheels' and the project's installs.
# A dry run compiles the same programs on a 2-core CPU that the GPU run compiles on its host's
# 16, each bench's tiny sizes notwithstanding; it checks the script, not the timings.
DRY_RUN_LIMIT_FACTOR = 3

# (name, limit in seconds, the bench's arguments on the GPU, its arguments in a dry run).
BENCHES = (
    ("clip", 140, ["clip", "--device", "cuda", "--rounds", "3"],
     ["clip", "--device", "cpu", "--batch-size", "32", "--steps", "2", "--rounds", "1"]),
    ("prior", 80, ["prior", "--device", "cuda", "--rounds", "3"],
     ["prior", "--device", "cpu", "--steps", "1", "--rounds", "1"]),
    # The search row (whole commands, a few minutes) is the CPU's table: it would not fit.
    ("sweep", 140, ["sweep", "--rounds", "3", "--search", "off"],
     ["sweep", "--batch-size", "32", "--steps", "1", "--rounds", "1", "--size", "small",
      "--search", "off"]),
    ("dataset", 80, ["dataset", "--device", "cuda", "--size", "full", "--seconds", "4"],
     ["dataset", "--device", "cpu", "--size", "small", "--seconds", "3", "--rounds", "1"]),
)  # fmt: skip


def machine_lines(dry_run: bool) -> list[str]:
    """What the figures were taken on: the GPU torch sees, the host, the frameworks."""
    lines = [
        f"host: {platform.node()}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}"
    ]
    import jax

    from policy_bridge.peers import torch_description, torch_gpu_name

    lines.append(
        f"jax {jax.__version__} ({jax.default_backend()}), {torch_description()}, CUDA GPU: "
        f"{torch_gpu_name()}"
    )
    lines.append("dry run: tiny sizes on the CPU, no figure to keep" if dry_run else "full run")
    return lines


def run_benches(out: Path, dry_run: bool, benches=BENCHES) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    report, records = out / "bench-gpu.txt", []
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "TF_CPP_MIN_LOG_LEVEL": "2"}
    if dry_run:
        env["JAX_PLATFORMS"] = "cpu"
    with open(report, "w") as text:
        text.write("\n".join(machine_lines(dry_run)) + "\n")
        for name, gpu_limit, gpu_args, dry_args in benches:
            limit = gpu_limit * DRY_RUN_LIMIT_FACTOR if dry_run else gpu_limit
            command = [
                sys.executable,
                "-m",
                "experiments.main",
                "bench",
                *(dry_args if dry_run else gpu_args),
            ]
            text.write(f"\n== bench {name}: {' '.join(command[3:])} (limit {limit} s)\n")
            text.flush()
            print(f"bench-gpu: {name} (limit {limit} s)", file=sys.stderr, flush=True)
            started = time.perf_counter()
            try:
                done = subprocess.run(
                    command,
                    stdout=text,
                    stderr=subprocess.STDOUT,
                    env=env,
                    timeout=limit,
                    check=False,
                )
                status = done.returncode
            except subprocess.TimeoutExpired:
                status = "timeout"
            seconds = round(time.perf_counter() - started, 1)
            text.write(f"== bench {name}: exit {status}, {seconds} s\n")
            text.flush()
            records.append(
                {"bench": name, "command": command[3:], "status": status, "seconds": seconds}
            )
    write_json_atomic(out / "bench-gpu.json", records)
    return records


def run_gpu_bench(args) -> int:
    records = run_benches(Path(args.out), args.dry_run)
    failed = [r["bench"] for r in records if r["status"] != 0]
    print(
        f"bench gpu: wrote {args.out}/bench-gpu.txt; failed: {', '.join(failed) or 'none'}",
        file=sys.stderr,
    )
    return 1 if failed else 0
