"""The demo's first stage: build a small paired dataset from generated gameplay-like videos.

Random-init encoders in the official layouts stand in for MineCLIP and AST, so the rows show
the plumbing (windows, shards, the frame cache), not real embeddings; those need the released
MineCLIP attn.pth and AST weights. The AV-CLIP demo then trains on synthetic embeddings.
"""

from pathlib import Path

from experiments.synthetic_video import write_video
from jaxclip.data.dataset_dir import read_manifest
from policy_bridge.dataset.encoders import write_random_encoders

DEMO_VIDEOS = {"forest/clip_a.mp4": 6.0, "cave/clip_b.mp4": 5.0, "cave/clip_c.mkv": 4.0}
DEMO_SKIP_SECONDS = 1.0  # The paper skips 120 s of intro; these clips are seconds long.


def run_dataset_demo(out: Path, run_command) -> None:
    videos = out / "videos"
    for index, (name, seconds) in enumerate(DEMO_VIDEOS.items()):
        if not (videos / name).is_file():
            audio = "pcm_s16le" if name.endswith(".mkv") else "aac"
            write_video(videos / name, seconds, audio_codec=audio, seed=index)
    encoders = out / "encoders_random"
    if not (encoders / "mineclip_attn.pth").is_file():
        write_random_encoders(encoders, "small")
    dataset = out / "dataset"
    build = [
        "build-dataset", "--videos", videos, "--mineclip", encoders / "mineclip_attn.pth",
        "--ast", encoders / "ast", "--out", dataset, "--skip-seconds", DEMO_SKIP_SECONDS,
        "--device", "cpu", "--task-from-folder",
    ]  # fmt: skip
    run_command(build)
    manifest = read_manifest(dataset)
    done = [s for s in manifest["sources"] if s["status"] == "done"]
    per_window = manifest["frames_encoded_per_window"]
    print(f"\nDataset from {len(DEMO_VIDEOS)} generated videos ({dataset})")
    print(f"  rows (1 s windows, 75 % overlap)   {manifest['rows']}")
    print(f"  shards                             {len(done)}")
    print(
        f"  image-encoder calls per window     {per_window:.2f} with the frame cache, 16 without "
        f"({100 * (1 - per_window / 16):.0f} % saved)"
    )
    print(
        "  these encoders are RANDOM: the rows show the plumbing only; real embeddings need "
        "the real MineCLIP (attn.pth) and AST weights"
    )
