"""The Audio-Video CLIP: its config, the two mapping networks, the symmetric InfoNCE loss, its
training step and its run.

The names a script uses::

    from jaxclip.clip import ClipConfig, init_clip, apply_clip, symmetric_infonce_loss
    from jaxclip.clip import ClipRun, init_clip_train_state, clip_train_step, train_clip_run
    from jaxclip.train.runners import make_epoch  # make_epoch(ClipRun(config, train_config))
"""

from jaxclip.clip.config import ClipConfig
from jaxclip.clip.loss import symmetric_infonce_loss
from jaxclip.clip.model import apply_clip, embed_audio, embed_video, init_clip
from jaxclip.clip.run import ClipRun, load_clip_run, train_clip_run
from jaxclip.clip.training import (
    clip_train_step,
    evaluate_clip,
    init_clip_train_state,
)

__all__ = [
    "ClipConfig",
    "ClipRun",
    "apply_clip",
    "clip_train_step",
    "embed_audio",
    "embed_video",
    "evaluate_clip",
    "init_clip",
    "init_clip_train_state",
    "load_clip_run",
    "symmetric_infonce_loss",
    "train_clip_run",
]
