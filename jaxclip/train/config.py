"""Frozen configs of a training run, and the recipes' rules; shared by every model."""

import dataclasses

from jaxclip.nn.optim import OptimConfig

RECIPES = ("default", "original")
MAX_INT = 2**31 - 1  # Counts and sizes: what an int32 on the device holds.
MAX_SEED = 2**63 - 1  # What every seeded generator takes: JAX's keys, numpy's and torch's.


MATMUL_PRECISIONS = ("highest", "high", "default")


@dataclasses.dataclass(frozen=True)
class Schedule:
    """How long a run trains by default, and how often it writes its checkpoint."""

    epochs: int
    checkpoint_every: int


@dataclasses.dataclass(frozen=True)
class RecipeRules:
    """How a recipe trains, beyond the hyperparameters (REFERENCE §1 and §2)."""

    # AV-CLIP only: the released train_avclip.py calls optimizer.step() twice per batch on the
    # same gradients (in train_batch and again in the loop); the published checkpoints had it.
    clip_steps_per_batch: int
    # Both: the original's batches cover the permuted set, the last one partial.
    train_partial_batch: bool
    # Prior only: train_audio_prior.py draws a fresh z at every validation pass.
    prior_fresh_validation_z: bool


RECIPE_RULES = {
    # Ours: one step per batch, full batches only (one compiled step), a fixed validation z.
    "default": RecipeRules(1, False, False),
    # What the released code actually did, for reproducing the published training.
    "original": RecipeRules(2, True, True),
}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """What must match for a run to be resumed; the epoch count may grow on resume."""

    batch_size: int = 1024  # The original's batch; the default recipe drops the partial one.
    seed: int = 0  # Seeds init, the per-epoch permutations and any per-step noise.
    optim: OptimConfig = OptimConfig()
    recipe: str = "default"  # A key of RECIPE_RULES: "default" or "original".
    # What the training step's matmuls read: "float32" (the recipe) or "bf16" (bf16 operands,
    # float32 accumulation; see jaxclip.nn.layers.PRECISIONS). Evaluation is always float32.
    precision: str = "float32"
    # jax's precision of the step's float32 matmuls (MATMUL_PRECISIONS). On GPUs JAX's own
    # default is TF32-like; torch's, and so the original's, is full float32: "highest".
    matmul_precision: str = "highest"

    def rules(self) -> RecipeRules:
        return RECIPE_RULES[self.recipe]


def config_to_dict(config) -> dict:
    """A JSON-ready dict of a (nested) config dataclass."""
    return dataclasses.asdict(config)


def train_config_from_dict(raw: dict) -> TrainConfig:
    """Inverse of config_to_dict for TrainConfig."""
    fields = dict(raw)
    fields["optim"] = OptimConfig(**fields["optim"])
    return TrainConfig(**fields)
