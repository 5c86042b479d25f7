"""The Audio-Video CLIP: its config, the two mapping networks, the symmetric InfoNCE loss, its
training step and its run.

The names a script uses::

    from jaxclip.clip import ClipConfig, init_clip, apply_clip, symmetric_infonce_loss
    from jaxclip.clip import init_clip_train_state, clip_train_step, make_clip_epoch_fn
"""

from jaxclip.clip.config import ClipConfig
from jaxclip.clip.loss import symmetric_infonce_loss
from jaxclip.clip.model import apply_clip, embed_audio, embed_video, init_clip
from jaxclip.clip.run import load_clip_run, train_clip_run
from jaxclip.clip.training import (
    bind_clip_step,
    clip_train_step,
    evaluate_clip,
    init_clip_train_state,
    make_clip_epoch_fn,
)

__all__ = [
    "ClipConfig",
    "apply_clip",
    "bind_clip_step",
    "clip_train_step",
    "embed_audio",
    "embed_video",
    "evaluate_clip",
    "init_clip",
    "init_clip_train_state",
    "load_clip_run",
    "make_clip_epoch_fn",
    "symmetric_infonce_loss",
    "train_clip_run",
]
