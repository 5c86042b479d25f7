"""Frozen configs for the Audio-Video CLIP model and its training run."""

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class MappingConfig:
    """One StyleGAN-style mapping network (REFERENCE §1)."""

    in_dim: int  # 527 for AST logits, 512 for MineCLIP video embeddings.
    out_dim: int = 512  # The shared audio-video CLIP space.
    hidden_dim: int = 1024  # Width of the 9 hidden layers in the original.
    num_layers: int = 10  # Equalized-LR layers; the original uses 10.
    lr_multiplier: float = 0.01  # StyleGAN's trick: stored weights are ~100x, effective lr 0.01x.
    leaky_slope: float = 0.2  # LeakyReLU after every layer, the last one included.
    bn_momentum: float = 0.1  # torch BatchNorm1d default, as the original.
    bn_eps: float = 1e-5  # torch BatchNorm1d default, as the original.

    def widths(self) -> list[int]:
        """Layer widths from input to output: in -> hidden x (num_layers-1) -> out."""
        return [self.in_dim] + [self.hidden_dim] * (self.num_layers - 1) + [self.out_dim]


@dataclasses.dataclass(frozen=True)
class ClipConfig:
    """The two mapping networks and the learned temperature."""

    audio: MappingConfig = MappingConfig(in_dim=527)
    video: MappingConfig = MappingConfig(in_dim=512)
    init_logit_scale: float = math.log(1 / 0.07)  # CLIP's initial temperature of 0.07.
    clamp_logit_scale: bool = False  # The original never clamps; open_clip clamps at ln(100).
    max_logit_scale: float = math.log(100.0)  # Only used when clamp_logit_scale is on.


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with torch semantics; the original's hyperparameters are the defaults."""

    learning_rate: float = 1e-3  # No schedule in the original.
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.01  # Decoupled, applied to every parameter as torch does.


RECIPES = ("default", "original")
MATMUL_PRECISIONS = ("highest", "high", "default")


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
    # float32 accumulation; see jaxclip.layers.PRECISIONS). Evaluation is always float32.
    precision: str = "float32"
    # jax's precision of the step's float32 matmuls (MATMUL_PRECISIONS). On GPUs JAX's own
    # default is TF32-like; torch's, and so the original's, is full float32: "highest".
    matmul_precision: str = "highest"

    def rules(self) -> RecipeRules:
        return RECIPE_RULES[self.recipe]


def config_to_dict(config) -> dict:
    """A JSON-ready dict of a (nested) config dataclass."""
    return dataclasses.asdict(config)


def clip_config_from_dict(raw: dict) -> ClipConfig:
    """Inverse of config_to_dict for ClipConfig."""
    fields = dict(raw)
    fields["audio"] = MappingConfig(**fields["audio"])
    fields["video"] = MappingConfig(**fields["video"])
    return ClipConfig(**fields)


def train_config_from_dict(raw: dict) -> TrainConfig:
    """Inverse of config_to_dict for TrainConfig."""
    fields = dict(raw)
    fields["optim"] = OptimConfig(**fields["optim"])
    return TrainConfig(**fields)
