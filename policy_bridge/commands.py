"""Subcommands of the torch side: export."""

import hashlib
import sys
from pathlib import Path

from jaxclip import __version__
from jaxclip.fileio import write_json_atomic
from jaxclip.rundir import checkpoint_path


def register(subparsers) -> None:
    export = subparsers.add_parser("export", help="write torch checkpoints in the original layouts")
    export.add_argument("--clip", required=True, help="finished train-clip run")
    export.add_argument("--prior", required=True, help="finished train-prior run (best epoch)")
    export.add_argument("--out", required=True, help="output directory")
    export.add_argument(
        "--base-checkpoint", help="full original AV-CLIP .pth (encoders included) to drop ours into"
    )
    export.add_argument(
        "--bare-state-dict",
        action="store_true",
        help="write audio_prior.pth as a bare state_dict (STEVE-1's form)",
    )
    export.set_defaults(handler=run_export)


def _file_digest(path) -> str:
    return hashlib.blake2b(Path(path).read_bytes(), digest_size=16).hexdigest()


def run_export(args) -> int:
    from jaxclip.clip_run import load_clip_run
    from policy_bridge.export import (
        clip_key_table,
        merge_into_base,
        prior_key_table,
        to_torch_state_dict,
    )
    from policy_bridge.torch_files import (
        load_state_dict_file,
        save_safetensors_atomic,
        save_torch_atomic,
    )
    from prior.training import load_prior_run

    # Everything is loaded and checked before the first file is written.
    clip_config, _, clip_state, clip_record = load_clip_run(args.clip)
    prior_config, _, prior_params, prior_record = load_prior_run(args.prior)
    if prior_config.condition_dim != clip_config.audio.out_dim:
        from jaxclip.errors import UserInputError

        raise UserInputError(
            f"{args.prior}: conditions on {prior_config.condition_dim}-d embeddings but the CLIP "
            f"run outputs {clip_config.audio.out_dim}-d"
        )
    avclip = to_torch_state_dict(clip_key_table(clip_state["params"], clip_state["model_state"]))
    prior = to_torch_state_dict(prior_key_table(prior_params))
    full_avclip = avclip
    if args.base_checkpoint:
        base = load_state_dict_file(args.base_checkpoint)
        full_avclip = merge_into_base(base, avclip, args.base_checkpoint)

    out = Path(args.out)
    manifest = {
        "tool": "steve-audio",
        "version": __version__,
        "avclip": {
            "config": clip_record["config"],
            "data_fingerprint": clip_record["data_fingerprint"],
            "checkpoint_digest": _file_digest(checkpoint_path(args.clip)),
            "base_checkpoint": str(args.base_checkpoint) if args.base_checkpoint else None,
            "shapes": {k: list(v.shape) for k, v in full_avclip.items()},
        },
        "audio_prior": {
            "config": prior_record["config"],
            "data_fingerprint": prior_record["data_fingerprint"],
            "checkpoint_digest": _file_digest(checkpoint_path(args.prior, "best")),
            "bare_state_dict": args.bare_state_dict,
            "shapes": {k: list(v.shape) for k, v in prior.items()},
        },
    }
    save_torch_atomic(out / "avclip.pth", {"state_dict": full_avclip})
    save_torch_atomic(
        out / "audio_prior.pth", prior if args.bare_state_dict else {"state_dict": prior}
    )
    save_safetensors_atomic(out / "avclip.safetensors", full_avclip, {"format": "pt"})
    save_safetensors_atomic(out / "audio_prior.safetensors", prior, {"format": "pt"})
    write_json_atomic(out / "manifest.json", manifest)
    print(
        f"wrote {out}: avclip.pth, audio_prior.pth, their .safetensors, manifest.json",
        file=sys.stderr,
    )
    return 0
