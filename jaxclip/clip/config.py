"""Frozen configs for the Audio-Video CLIP model and its training run."""

import dataclasses
import math

from jaxclip.nn.mapping import MappingConfig
from jaxclip.train.config import Schedule

CLIP_SCHEDULE = Schedule(epochs=100, checkpoint_every=10)


@dataclasses.dataclass(frozen=True)
class ClipConfig:
    """The two mapping networks and the learned temperature."""

    audio: MappingConfig = MappingConfig(in_dim=527)
    video: MappingConfig = MappingConfig(in_dim=512)
    init_logit_scale: float = math.log(1 / 0.07)  # CLIP's initial temperature of 0.07.
    clamp_logit_scale: bool = False  # The original never clamps; open_clip clamps at ln(100).
    max_logit_scale: float = math.log(100.0)  # Only used when clamp_logit_scale is on.


def clip_config_from_dict(raw: dict) -> ClipConfig:
    """Inverse of config_to_dict for ClipConfig."""
    fields = dict(raw)
    fields["audio"] = MappingConfig(**fields["audio"])
    fields["video"] = MappingConfig(**fields["video"])
    return ClipConfig(**fields)
