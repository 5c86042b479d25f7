"""The benches' FLOP counts against hand counts for small networks, the bf16 decisions with
the measured products replaced, and the prepared GPU bench: its commands, its time budget
and its dry run on the CPU."""

import dataclasses
import json
import sys

import pytest

from experiments.bench import gpu
from experiments.bench.work import NATIVE_BF16_SHARE, peak_line, work_line
from experiments.cli.training import bf16_warning
from jaxclip.clip.run import clip_step_flops
from jaxclip.nn.mapping import MappingConfig
from jaxclip.parallel.product_rate import XLA_BF16_GAIN
from jaxclip.train.work import tower_products
from prior.config import PriorConfig
from prior.training import prior_step_flops


def test_a_tower_by_hand():
    # 3 -> 4 -> 2: forward 2*3*4 + 2*4*2 = 40; weight gradients 40; the input gradient of
    # the second layer only (16): the first layer's input is data.
    assert tower_products([3, 4, 2]) == 96
    assert tower_products([3, 4, 2], input_needs_gradient=True) == 120
    assert tower_products([7, 5]) == 2 * 70  # One layer of data: no input gradient at all.


def test_a_small_clip_step_by_hand():
    audio = MappingConfig(in_dim=3, out_dim=2, hidden_dim=4, num_layers=2)  # 3 -> 4 -> 2
    video = MappingConfig(in_dim=5, out_dim=2, hidden_dim=4, num_layers=2)  # 5 -> 4 -> 2
    # Per sample: audio 96; video forward 2*5*4 + 2*4*2 = 56, so 2*56 + 16 = 128. The 5x5
    # logits of 2-d embeddings: forward 2*5*5*2 = 100, both gradients 200.
    assert clip_step_flops(audio, video, 5) == 5 * (96 + 128) + 300


def test_the_paper_clip_step_by_hand():
    audio, video = MappingConfig(in_dim=527), MappingConfig(in_dim=512)
    hidden = 8 * 2 * 1024 * 1024  # The 8 hidden-to-hidden layers, forward.
    forward_a = 2 * 527 * 1024 + hidden + 2 * 1024 * 512
    forward_v = 2 * 512 * 1024 + hidden + 2 * 1024 * 512
    per_sample = 3 * (forward_a + forward_v) - 2 * 527 * 1024 - 2 * 512 * 1024
    assert clip_step_flops(audio, video, 1024) == 1024 * per_sample + 6 * 1024 * 1024 * 512


def test_a_small_prior_step_by_hand():
    config = PriorConfig(input_dim=3, condition_dim=2, hidden_dim=4, latent_dim=1)
    # Encoder [3 + 2] -> 4 -> 4 -> 2: forward 2*(20 + 16 + 8) = 88; 2*88 + (32 + 16) = 224.
    # Decoder [1 + 2] -> 4 -> 4 -> 3: forward 2*(12 + 16 + 12) = 80; 160 + (32 + 24) = 216;
    # the gradient reaches z (1 of its 3 inputs) through the first layer: 2*1*4 = 8.
    assert prior_step_flops(config, 2) == 2 * (224 + 216 + 8)


def test_the_lines_show_work_rate_and_share():
    peak = {"rates": {"jnp.dot": 200e9, "torch.mm": 150e9}, "best": "jnp.dot", "peak": 200e9,
            "threads": 2}  # fmt: skip
    assert peak_line("float32", peak) == (
        "host peak, float32 2048^3 products: 200 GFLOP/s (jnp.dot 200, torch.mm 150; torch on "
        "2 threads)"
    )
    line = work_line("jax", 4_000_000_000, 10.0, peak)
    assert "4.00 GFLOP a step" in line and "40.0 GFLOP/s" in line and "20.0% of the host" in line


@pytest.mark.parametrize(
    ("probe", "warned"),
    [
        ((False, 40e9, 70e9), True),
        ((True, 900e9, 200e9), False),
    ],
)
def test_bf16_runs_are_warned_of_where_bf16_products_are_not_faster(probe, warned):
    line = bf16_warning("bf16", probe=lambda: probe)
    if not warned:
        assert line is None
        return
    assert line.startswith("warning: --precision bf16 will train slower than float32 here")
    assert "40 GFLOP/s on this CPU against 70 in float32" in line
    assert "--precision float32" in line


def test_float32_runs_never_probe():
    def never():
        raise AssertionError("probed")

    assert bf16_warning("float32", probe=never) is None


def test_the_thresholds():
    assert NATIVE_BF16_SHARE == 0.5 and XLA_BF16_GAIN == 1.2


def test_the_torch_bf16_peer_is_skipped_with_a_reason(capsys):
    """bench clip on a host without native bf16 products: one line, and no bf16 peer."""
    from experiments.bench import clip
    from experiments.cli.parser import build_parser

    built = []

    def trainer(data, batch_size, steps, seed, autocast, device="cpu"):
        built.append(autocast)
        return lambda: 100.0

    peaks_asked = []

    def peak(precision, torch_too=True):
        peaks_asked.append((precision, torch_too))
        return {"rates": {"jnp.dot": 1e11}, "best": "jnp.dot", "peak": 1e11, "threads": 2}

    measures = dataclasses.replace(
        clip.CLIP_MEASURES,
        jax=lambda *a: lambda: 200.0,
        torch=trainer,
        torch_bf16_probe=lambda: (False, 1.2e9, 70e9),
        host_peak=peak,
        product_rates=lambda: {},
    )
    args = build_parser().parse_args(["bench", "clip", "--batch-size", "8", "--steps", "1",
                                      "--rounds", "2"])  # fmt: skip
    assert clip.run_bench_clip(args, measures) == 0
    out = capsys.readouterr().out
    assert built == [False]
    assert (
        "torch bf16 autocast: skipped: torch's bf16 products run at 1.2 GFLOP/s here against 70 "
        "in float32 (no native bf16 on this CPU)" in out
    )
    assert "--torch-bf16 runs it anyway" in out
    assert "jax / torch float32 eager: 2.00–2.00–2.00x" in out
    # The float32 peak still measures torch's float32 products: only its bf16 ones are slow.
    assert peaks_asked == [("float32", True)]
    args.torch_bf16 = True
    clip.run_bench_clip(args, measures)
    assert built == [False, False, True]
    assert peaks_asked[1:] == [("float32", True), ("bf16", False)]


def test_the_gpu_commands_are_valid_and_fit_the_budget():
    from experiments.cli.bench import check_device_report
    from experiments.cli.parser import build_parser

    assert sum(limit for _, limit, _, _ in gpu.BENCHES) + gpu.SETUP_SECONDS <= gpu.TOTAL_SECONDS
    assert gpu.TOTAL_SECONDS <= 8 * 60
    names = [name for name, *_ in gpu.BENCHES]
    assert names == ["clip", "prior", "sweep", "dataset"]
    for _, _, on_gpu, dry in gpu.BENCHES:
        for argv in (on_gpu, dry):
            check_device_report(build_parser().parse_args(["bench", *argv]))
    clip, prior, sweep, dataset = (on_gpu for _, _, on_gpu, _ in gpu.BENCHES)
    assert clip[:3] == ["clip", "--device", "cuda"] and prior[:3] == ["prior", "--device", "cuda"]
    assert dataset[:5] == ["dataset", "--device", "cuda", "--size", "full"]
    assert "--size" not in sweep  # Both sizes, the paper's too.


def test_a_failing_or_slow_bench_is_recorded_and_the_next_runs(tmp_path, monkeypatch):
    # Stand-in benches: the script's own loop, limits and records, on commands that fail,
    # hang and succeed. (The real benches run in the dry run below.)
    benches = (("fails", 30, [], ["--no-such-bench"]), ("slow", 1, [], ["slow"]),
               ("works", 30, [], ["--version"]))  # fmt: skip
    real_run = gpu.subprocess.run

    def run(command, **options):
        if command[-1] == "slow":
            command = [sys.executable, "-c", "import time; time.sleep(5)"]
        else:
            command = [c for c in command if c != "bench"]
        return real_run(command, **options)

    monkeypatch.setattr(gpu.subprocess, "run", run)
    records = gpu.run_benches(tmp_path, dry_run=True, benches=benches)
    assert [(r["bench"], r["status"]) for r in records] == [
        ("fails", 2),
        ("slow", "timeout"),
        ("works", 0),
    ]
    text = (tmp_path / "bench-gpu.txt").read_text()
    assert "== bench slow: exit timeout" in text and "steve-audio 0." in text
    assert "(limit 3 s)" in text and "(limit 90 s)" in text  # A dry run's limits are 3x.
    assert json.loads((tmp_path / "bench-gpu.json").read_text()) == records
    on_gpu = gpu.run_benches(tmp_path / "gpu", dry_run=False, benches=(("slow", 1, ["slow"], []),))
    assert on_gpu[0]["status"] == "timeout"
    assert "(limit 1 s)" in (tmp_path / "gpu" / "bench-gpu.txt").read_text()


def test_the_dry_run_runs_every_bench_on_the_cpu(cli, tmp_path):
    """The prepared script itself, tiny sizes on the CPU: every bench exits 0 and prints its
    figures into the one file."""
    result = cli("bench", "gpu", "--dry-run", "--out", tmp_path)
    assert result.code == 0, result.err
    text = (tmp_path / "bench-gpu.txt").read_text()
    for expected in (
        "== bench clip: exit 0",
        "== bench prior: exit 0",
        "== bench sweep: exit 0",
        "== bench dataset: exit 0",
        "of the host's peak",
        "dry run",
    ):
        assert expected in text, expected


def test_bench_gpu_needs_an_out_folder(cli):
    result = cli("bench", "gpu", "--dry-run")
    assert result.code == 2
    assert result.err.strip() == (
        "error: steve-audio bench gpu: the following arguments are required: --out (see "
        "steve-audio bench gpu --help)"
    )


def test_the_stolen_share_of_cpu_time_is_read_from_proc_stat_and_warned_of(tmp_path):
    from experiments.bench.steal import cpu_times, steal_line

    stat = tmp_path / "stat"
    # user nice system idle iowait irq softirq steal guest guest_nice
    stat.write_text("cpu  100 0 20 800 5 0 5 70 40 0\ncpu0 50 0 10 400 2 0 3 35 20 0\n")
    assert cpu_times(stat) == (70, 1000)  # Guest time is counted inside user already.
    stat.write_text("intr 1 2 3\n")
    assert cpu_times(stat) is None
    assert cpu_times(tmp_path / "absent") is None
    assert steal_line((10, 1000), (19, 2000)) == (
        "cpu time stolen by the hypervisor during this bench: 0.9%"
    )
    warned = steal_line((10, 1000), (60, 2000))
    assert warned.startswith("cpu time stolen by the hypervisor during this bench: 5.0%; warning:")
    assert steal_line(None, (1, 2)) is None and steal_line((1, 2), (1, 2)) is None


def test_the_torch_bf16_probe_keeps_the_best_of_its_windows():
    from experiments.bench.work import PROBE_WINDOWS, torch_bf16_probe

    # A stall in bf16's first window (8.5 GFLOP/s, as seen under steal), then its own rate.
    seen = {"bf16": iter([8.5e9, 190e9, 185e9]), "float32": iter([160e9, 167e9, 150e9])}
    asked = []

    def rate(dtype, size, seconds):
        asked.append((dtype, size, seconds))
        return next(seen[dtype])

    assert PROBE_WINDOWS == 3
    assert torch_bf16_probe(256, 0.1, rate=rate) == (True, 190e9, 167e9)
    assert asked == [("bf16", 256, 0.1), ("float32", 256, 0.1)] * 3
    slow = {"bf16": iter([1.2e9] * 3), "float32": iter([70e9] * 3)}
    assert torch_bf16_probe(rate=lambda d, s, t: next(slow[d])) == (False, 1.2e9, 70e9)
    half = {"bf16": iter([35e9] * 3), "float32": iter([70e9] * 3)}
    assert torch_bf16_probe(rate=lambda d, s, t: next(half[d]))[0] is True  # Half: native.
