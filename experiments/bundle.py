"""``export``: a finished AV-CLIP run and a finished prior run as the torch files the original
code and STEVE-1 load, with a manifest of where they came from."""

from pathlib import Path

from jaxclip import __version__
from jaxclip.errors import UserInputError
from jaxclip.fileio import file_digest, write_json_atomic
from jaxclip.train.rundir import checkpoint_path


def export_bundle(
    clip_dir, prior_dir, out, *, base_checkpoint=None, bare_state_dict: bool = False
) -> Path:
    """Writes ``out``/avclip.pth, audio_prior.pth, their .safetensors and manifest.json, each
    atomically, once everything is loaded and checked; ``base_checkpoint``: a full original
    AV-CLIP .pth whose mapping networks ours replace; ``bare_state_dict``: the prior as a
    bare state_dict (STEVE-1's form). Returns ``out``."""
    from jaxclip.clip.run import load_clip_run
    from policy_bridge.export import (
        clip_key_table,
        merge_into_base,
        prior_key_table,
        to_torch_state_dict,
    )
    from policy_bridge.models.torch_files import (
        load_state_dict_file,
        save_safetensors_atomic,
        save_torch_atomic,
    )
    from prior.training import load_prior_run

    # Everything is loaded and checked before the first file is written.
    clip_config, _, clip_state, clip_record = load_clip_run(clip_dir)
    prior_config, _, prior_params, prior_record = load_prior_run(prior_dir)
    if prior_config.condition_dim != clip_config.audio.out_dim:
        raise UserInputError(
            f"{prior_dir}: conditions on {prior_config.condition_dim}-d embeddings but the CLIP "
            f"run outputs {clip_config.audio.out_dim}-d"
        )
    avclip = to_torch_state_dict(clip_key_table(clip_state["params"], clip_state["model_state"]))
    prior = to_torch_state_dict(prior_key_table(prior_params))
    full_avclip = avclip
    if base_checkpoint:
        base = load_state_dict_file(base_checkpoint)
        full_avclip = merge_into_base(base, avclip, base_checkpoint)

    out = Path(out)
    manifest = {
        "tool": "steve-audio",
        "version": __version__,
        "avclip": {
            "config": clip_record["config"],
            "data_fingerprint": clip_record["data_fingerprint"],
            "checkpoint_digest": file_digest(checkpoint_path(clip_dir)),
            "base_checkpoint": str(base_checkpoint) if base_checkpoint else None,
            "shapes": {k: list(v.shape) for k, v in full_avclip.items()},
        },
        "audio_prior": {
            "config": prior_record["config"],
            "data_fingerprint": prior_record["data_fingerprint"],
            "checkpoint_digest": file_digest(checkpoint_path(prior_dir, "best")),
            "bare_state_dict": bare_state_dict,
            "shapes": {k: list(v.shape) for k, v in prior.items()},
        },
    }
    save_torch_atomic(out / "avclip.pth", {"state_dict": full_avclip})
    save_torch_atomic(out / "audio_prior.pth", prior if bare_state_dict else {"state_dict": prior})
    save_safetensors_atomic(out / "avclip.safetensors", full_avclip, {"format": "pt"})
    save_safetensors_atomic(out / "audio_prior.safetensors", prior, {"format": "pt"})
    write_json_atomic(out / "manifest.json", manifest)
    return out
