"""The Audio-Video CLIP: two mapping networks and a learned log temperature."""

import jax
import jax.numpy as jnp

from jaxclip.clip.config import ClipConfig
from jaxclip.nn.mapping import apply_mapping, init_mapping


def init_clip(key, config: ClipConfig) -> tuple[dict, dict]:
    """Returns ``(params, state)``.

    params: ``{"audio": mapping, "video": mapping, "logit_scale": ()}``;
    state: ``{"audio": {"bn": ...}, "video": {"bn": ...}}`` (BatchNorm running statistics).
    """
    audio_key, video_key = jax.random.split(key)
    audio_params, audio_state = init_mapping(audio_key, config.audio)
    video_params, video_state = init_mapping(video_key, config.video)
    params = {
        "audio": audio_params,
        "video": video_params,
        "logit_scale": jnp.asarray(config.init_logit_scale, jnp.float32),
    }
    return params, {"audio": audio_state, "video": video_state}


def apply_clip(
    params: dict,
    state: dict,
    audio: jax.Array,
    video: jax.Array,
    config: ClipConfig,
    *,
    train,
    mask: jax.Array | None = None,
    precision: str = "float32",
    mapping_inputs: dict | None = None,
) -> tuple[jax.Array, jax.Array, dict]:
    """(B, 527), (B, 512) -> audio (B, 512), video (B, 512) unnormalised, and the new state.

    ``mask`` (B,) marks the real rows of a padded batch for the BatchNorm statistics.
    ``mapping_inputs``: ``lr_multiplier`` and ``leaky_slope`` of both towers as a program's
    traced inputs (``jaxclip.nn.mapping.apply_mapping``); None reads each tower's config.
    """
    towers = {}
    for name, inputs, tower in (("audio", audio, config.audio), ("video", video, config.video)):
        towers[name] = apply_mapping(
            params[name],
            state[name],
            inputs,
            tower,
            train=train,
            mask=mask,
            precision=precision,
            **(mapping_inputs or {}),
        )
    (audio_out, audio_state), (video_out, video_state) = towers["audio"], towers["video"]
    return audio_out, video_out, {"audio": audio_state, "video": video_state}


def embed_audio(params: dict, state: dict, audio: jax.Array, config: ClipConfig) -> jax.Array:
    """(B, 527) -> (B, 512): the audio tower alone, in evaluation mode, unnormalised."""
    out, _ = apply_mapping(params["audio"], state["audio"], audio, config.audio, train=False)
    return out


def embed_video(params: dict, state: dict, video: jax.Array, config: ClipConfig) -> jax.Array:
    """(B, 512) -> (B, 512): the video tower alone, in evaluation mode, unnormalised."""
    out, _ = apply_mapping(params["video"], state["video"], video, config.video, train=False)
    return out
