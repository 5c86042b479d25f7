"""The prior's datasets: 512-d audio-CLIP embeddings paired with MineCLIP video embeddings."""

from jaxclip.data.pairs import MINECLIP_DIM, load_pairs
from jaxclip.errors import command

PRIOR_AUDIO_HINT = (
    "; the prior takes 512-d audio-CLIP embeddings, not 527-d AST logits: "
    f"build its data with `{command('prior_data')}`"
)


def load_prior_pairs(path, drop_nonfinite: bool):
    return load_pairs(
        path, audio_dim=MINECLIP_DIM, drop_nonfinite=drop_nonfinite, audio_hint=PRIOR_AUDIO_HINT
    )
