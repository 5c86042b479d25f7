"""Plants known bugs one at a time and reports which ones the tests let through.

Not part of ``make test``: ``make mutate`` (or ``python tests/mutation_check.py [-k TEXT]``)
is for whoever changes the code a mutation touches. Each mutation names the file, a pattern
that must occur in it exactly once, its replacement, and the tests to run; the file is
restored after each run, whatever happens.
"""

import argparse
import dataclasses
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAIRING = ("tests/test_pairing.py", "tests/test_dataset.py")


@dataclasses.dataclass(frozen=True)
class Mutation:
    name: str
    path: str
    pattern: str
    replacement: str
    tests: tuple[str, ...] = PAIRING


AUDIO_OFFSET = "for offset in np.round(starts[begin : begin + self.batch_size] * SAMPLE_RATE)"
CHANNEL_MEAN = "return data.mean(axis=0).astype(np.float32)"
LINEAR = 'flags = {"linear": cv2.INTER_LINEAR,'
MUTATIONS = (
    Mutation(
        "audio window shifted by 0.25 s",
        "policy_bridge/window_encoder.py",
        AUDIO_OFFSET,
        AUDIO_OFFSET.replace("SAMPLE_RATE)", "SAMPLE_RATE + 4000)"),
    ),
    Mutation(
        "the skip applied to the audio only",
        "policy_bridge/dataset_build.py",
        "            starts,\n            settings.frame_sampling,",
        "            starts - settings.skip_seconds,\n            settings.frame_sampling,",
    ),
    Mutation(
        "audio offsets at 44.1 kHz",
        "policy_bridge/window_encoder.py",
        AUDIO_OFFSET,
        AUDIO_OFFSET.replace("SAMPLE_RATE)", "44100)"),
    ),
    Mutation(
        "resampling to 16001 Hz",
        "policy_bridge/audio_io.py",
        'layout="mono", rate=SAMPLE_RATE)',
        'layout="mono", rate=SAMPLE_RATE + 1)',
    ),
    Mutation(
        "the left channel only",
        "policy_bridge/audio_io.py",
        CHANNEL_MEAN,
        "return data[0].astype(np.float32)",
    ),
    Mutation(
        "PyAV's mono downmix, (L + R) / sqrt(2)",
        "policy_bridge/audio_io.py",
        CHANNEL_MEAN,
        "return (data.sum(axis=0) / np.sqrt(data.shape[0])).astype(np.float32)",
    ),
    Mutation(
        "INTER_AREA for linear",
        "policy_bridge/media.py",
        LINEAR,
        LINEAR.replace("INTER_LINEAR", "INTER_AREA"),
    ),
    Mutation(
        "INTER_NEAREST for linear",
        "policy_bridge/media.py",
        LINEAR,
        LINEAR.replace("INTER_LINEAR", "INTER_NEAREST"),
    ),
    Mutation(
        "BGR frames",
        "policy_bridge/media.py",
        'to_ndarray(format="rgb24")',
        'to_ndarray(format="bgr24")',
    ),
    Mutation(
        "MineCLIP's mean and std swapped",
        "policy_bridge/mineclip_model.py",
        "torch.tensor(MINECLIP_MEAN).view(1, 3, 1, 1), False)",
        "torch.tensor(MINECLIP_STD).view(1, 3, 1, 1), False)",
        ("tests/test_mineclip.py",),
    ),
    Mutation(
        "MineCLIP's mean in BGR order",
        "policy_bridge/mineclip_model.py",
        "MINECLIP_MEAN = (0.3331, 0.3245, 0.3051)",
        "MINECLIP_MEAN = (0.3051, 0.3245, 0.3331)",
        ("tests/test_mineclip.py",),
    ),
    Mutation(
        "audio placed from its first sample, not its time",
        "policy_bridge/audio_io.py",
        "            stamp = round((float(frame.time) - origin) * rate)",
        "            stamp = position if position is not None else 0",
    ),
    Mutation(
        "holes in the audio collapse",
        "policy_bridge/audio_io.py",
        "        elif stamp - position > tolerance:",
        "        elif False:",
    ),
    Mutation(
        "windows over a hole kept",
        "policy_bridge/windows.py",
        "    return starts[~hit], starts[hit]",
        "    return starts, starts[hit]",
    ),
    Mutation(
        "round instead of floor frame sampling",
        "policy_bridge/windows.py",
        "return np.linspace(0, WINDOW_TICKS - 1, FRAMES_PER_WINDOW, dtype=np.int64)",
        "return np.round(np.linspace(0, WINDOW_TICKS - 1, FRAMES_PER_WINDOW)).astype(np.int64)",
    ),
    Mutation(
        "video timed from its own first frame",
        "policy_bridge/media.py",
        "        origin = container_origin(container) if origin_s is None else origin_s\n",
        "        origin = container_origin(container) if origin_s is None else origin_s\n"
        "        origin += probe_video(path).span.start_s\n",
    ),
)


def run(mutation: Mutation) -> bool:
    """True when some test fails with the mutation in place."""
    path = ROOT / mutation.path
    original = path.read_text()
    if original.count(mutation.pattern) != 1:
        raise SystemExit(f"{mutation.name}: the pattern is not in {mutation.path} exactly once")
    path.write_text(original.replace(mutation.pattern, mutation.replacement))
    try:
        command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider"]
        result = subprocess.run([*command, *mutation.tests], cwd=ROOT, capture_output=True)
    finally:
        path.write_text(original)
    return result.returncode != 0


def main() -> int:
    # A kill (SIGTERM) unwinds like Ctrl-C, so the ``finally`` restores the mutated file.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-k", default="", help="only mutations whose name contains this")
    chosen = [m for m in MUTATIONS if parser.parse_args().k.lower() in m.name.lower()]
    survivors = []
    for mutation in chosen:
        caught = run(mutation)
        print(f"{'caught  ' if caught else 'SURVIVED'}  {mutation.name}", flush=True)
        survivors += [] if caught else [mutation.name]
    print(f"{len(chosen) - len(survivors)} caught, {len(survivors)} survived")
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
