"""Synthetic paired embeddings with a known latent structure, for the demo and the tests.

The generative story, in plain words:

* A *world* (fixed by ``world_seed``) has ``num_tasks`` task centres in a ``latent_dim`` space
  and two fixed random nonlinear maps: ``audio = 3*tanh(z A1) A2 - 4`` (shaped like AST logits,
  527-d) and ``video = softplus(z V1) V2`` (512-d). Audio and video are therefore two
  *different* nonlinear views of one latent.
* A *dataset* (drawn by ``seed``) is a set of episodes. Each episode picks a task, adds an
  episode offset to its centre, and walks slowly in latent space for ``episode_length`` steps,
  like consecutive overlapping 1-second windows of gameplay.
* Each view then gets its own independent noise, so the pair is recoverable but not exactly.

Two files drawn with different ``seed`` and the same ``world_seed`` share the maps and tasks
but not the episodes, so training on one and evaluating on the other measures generalisation.
Retrieval is learnable (the latent is shared) but not trivial (neighbouring windows of an
episode are near-duplicates, and both views are noisy).
"""

import dataclasses

import numpy as np

from jaxclip.data.pairs import AST_LOGITS_DIM, MINECLIP_DIM
from jaxclip.errors import UserInputError, option
from jaxclip.memory import available_memory_bytes


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    num_tasks: int = 12  # As many as the paper's audio-prompt tasks.
    latent_dim: int = 32  # Small enough that the nets can recover it from either view.
    hidden_dim: int = 256  # Width of the random nonlinear views.
    episode_length: int = 40  # Windows per episode; neighbours are near-duplicates.
    task_spread: float = 1.0  # Spread of task centres.
    episode_spread: float = 0.5  # How far an episode sits from its task centre.
    drift: float = 0.08  # Per-window random-walk step inside an episode.
    audio_noise: float = 0.6  # Per-view noise; sets how hard exact-pair retrieval is.
    video_noise: float = 0.15


def peak_bytes_per_row(config: SynthConfig = SynthConfig()) -> int:
    """Peak memory of ``synthesize`` per row: its float64 temporaries (the latent walk, both
    hidden layers, both views and a noise draw of each) plus the float32 results."""
    float64_values = (
        2 * config.latent_dim + 2 * config.hidden_dim + 2 * (AST_LOGITS_DIM + MINECLIP_DIM)
    )
    return 8 * float64_values + 4 * (AST_LOGITS_DIM + MINECLIP_DIM) + 3 * 4


def check_fits_in_memory(n: int, config: SynthConfig = SynthConfig()) -> None:
    """Refuses, at once, a size that would run out of memory after minutes of work."""
    needed, available = n * peak_bytes_per_row(config), available_memory_bytes()
    if available is not None and needed > available:
        raise UserInputError(
            f"{option('n')} {n} needs about {needed / 2**30:.1f} GiB, more than the "
            f"{available / 2**30:.1f} GiB of memory available; lower {option('n')}"
        )


def _world(world_seed: int, config: SynthConfig) -> dict[str, np.ndarray]:
    rng = np.random.default_rng([world_seed, 0x5EED])
    d, h = config.latent_dim, config.hidden_dim
    return {
        "centres": rng.normal(0, config.task_spread, (config.num_tasks, d)),
        "A1": rng.normal(0, 1 / np.sqrt(d), (d, h)),
        "A2": rng.normal(0, 1 / np.sqrt(h), (h, AST_LOGITS_DIM)) * 3,
        "V1": rng.normal(0, 1 / np.sqrt(d), (d, h)),
        "V2": rng.normal(0, 1 / np.sqrt(h), (h, MINECLIP_DIM)),
    }


def synthesize(
    n: int, seed: int, world_seed: int = 0, config: SynthConfig = SynthConfig()
) -> dict[str, np.ndarray]:
    """Returns ``audio`` (n, 527), ``video`` (n, 512) float32 and ``task``/``episode``/``time``."""
    if n <= 0:
        raise ValueError("n must be positive")
    world = _world(world_seed, config)
    rng = np.random.default_rng([seed, 0xDA7A])
    num_episodes = -(-n // config.episode_length)
    episode_task = rng.integers(0, config.num_tasks, num_episodes)
    episode_offset = rng.normal(0, config.episode_spread, (num_episodes, config.latent_dim))
    steps = rng.normal(0, config.drift, (num_episodes, config.episode_length, config.latent_dim))
    walk = np.cumsum(steps, axis=1)
    latent = world["centres"][episode_task][:, None] + episode_offset[:, None] + walk
    latent = latent.reshape(-1, config.latent_dim)[:n]
    episode = np.repeat(np.arange(num_episodes), config.episode_length)[:n]
    time = np.tile(np.arange(config.episode_length), num_episodes)[:n]

    audio = 3 * np.tanh(latent @ world["A1"]) @ world["A2"] - 4
    audio += rng.normal(0, config.audio_noise, audio.shape)
    video = np.logaddexp(0, latent @ world["V1"]) @ world["V2"]
    video += rng.normal(0, config.video_noise, video.shape)
    return {
        "audio": audio.astype(np.float32),
        "video": video.astype(np.float32),
        "task": episode_task[episode].astype(np.int32),
        "episode": episode.astype(np.int32),
        "time": time.astype(np.int32),
    }
