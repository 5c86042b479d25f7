"""The Audio-Video CLIP as a kind of run (``jaxclip.train.kind.RunKind``), and its run
directories: created, resumed and loaded by the engine's ``jaxclip.train.run``."""

import dataclasses

from jaxclip.clip.config import CLIP_SCHEDULE, ClipConfig, clip_config_from_dict
from jaxclip.clip.training import (
    MIN_PARTIAL_CLIP_ROWS,
    clip_train_step,
    init_clip_train_state,
    validation_metrics,
)
from jaxclip.errors import UserInputError, field
from jaxclip.memory import FLOAT_BYTES, step_estimate
from jaxclip.nn.mapping import LAYER_LIMIT_REASON, MAX_NUM_LAYERS
from jaxclip.train.config import TrainConfig, config_to_dict, train_config_from_dict
from jaxclip.train.kind import bind_step
from jaxclip.train.run import load_run, train_run
from jaxclip.train.settings import (
    POSITIVE,
    POSITIVE_INT,
    STATE,
    STATIC,
    TRACED,
    AnyValue,
    DeclaredSettings,
    Interval,
    Setting,
    config_roots,
    kind_settings,
)
from jaxclip.train.work import tower_products

KIND = "clip"


def _both_towers(name: str) -> tuple[str, str]:
    """Both mapping nets share their settings."""
    return (f"config.audio.{name}", f"config.video.{name}")


CLIP_SETTINGS = kind_settings(
    "pairs",
    "seeds the init and the epochs' permutations",
    config_roots(config=ClipConfig(), train_config=TrainConfig(), schedule=CLIP_SCHEDULE),
    sweep_epochs=True,
    model_last=(
        Setting(
            "clamp_logit_scale",
            ("config.clamp_logit_scale",),
            bool,
            AnyValue(),
            TRACED,
            True,
            "clamp the logit scale at ln(100) after each step (open_clip)",
        ),
        Setting(
            "hidden_dim",
            _both_towers("hidden_dim"),
            int,
            POSITIVE_INT,
            STATIC,
            True,
            "mapping-net width (the paper: 1024)",
        ),
        Setting(
            "num_layers",
            _both_towers("num_layers"),
            int,
            Interval(
                1,
                MAX_NUM_LAYERS,
                what=f"a positive integer in [1, {MAX_NUM_LAYERS}]",
                why=LAYER_LIMIT_REASON,
            ),
            STATIC,
            True,
            "equalized-LR layers per mapping net (the paper: 10)",
        ),
        Setting(
            "logit_scale_init",
            ("config.init_logit_scale",),
            float,
            AnyValue(),
            STATE,
            True,
            "the logit scale at epoch 0, ln(1 / temperature) (CLIP: ln(1 / 0.07))",
        ),
        Setting(
            "lr_multiplier",
            _both_towers("lr_multiplier"),
            float,
            POSITIVE,
            TRACED,
            True,
            "the mapping nets' equalized-LR multiplier (StyleGAN, the paper: 0.01)",
        ),
        Setting(
            "leaky_slope",
            _both_towers("leaky_slope"),
            float,
            AnyValue(),
            TRACED,
            True,
            "the negative slope of the mapping nets' LeakyReLU (the paper: 0.2)",
        ),
    ),
)


@dataclasses.dataclass(frozen=True)
class ClipRun(DeclaredSettings):
    """An AV-CLIP run's configs, and what the training engine asks of them."""

    config: ClipConfig
    train_config: TrainConfig
    name = KIND
    settings = CLIP_SETTINGS
    min_partial_rows = MIN_PARTIAL_CLIP_ROWS
    advice = f"lower {field('hidden_dim')}, {field('num_layers')} or {field('batch_size')}"

    def init_state(self) -> dict:
        return init_clip_train_state(self.config, self.train_config)

    def make_step(self, hyper: dict, batch_sharding=None):
        steps_per_batch = self.train_config.rules().clip_steps_per_batch
        return bind_step(
            clip_train_step,
            self.train_config,
            hyper,
            config=self.config,
            optimizer_steps=steps_per_batch,
        )

    def evaluate(self, state: dict, val_data: dict) -> dict:
        seed = (self.train_config.seed, int(state["epoch"]))
        batch_size = self.train_config.batch_size
        return validation_metrics(state, val_data, self.config, batch_size, seed=seed)

    def describe(self, state: dict) -> dict:
        return {"logit_scale": float(state["params"]["logit_scale"])}

    def record(self, train_data: dict) -> dict:
        return {
            "config": {
                "model": config_to_dict(self.config),
                "train": config_to_dict(self.train_config),
            }
        }

    def select_best(self, has_validation: bool) -> None:
        return None

    def check(self, train_data: dict, devices: int) -> tuple[str, ...]:
        batch_size, num_rows = self.train_config.batch_size, train_data["audio"].shape[0]
        check_clip_batch(batch_size, devices)
        if self.train_config.rules().train_partial_batch and num_rows % batch_size == 1:
            return (
                "warning: the last batch of each epoch would hold 1 row; it is skipped, as "
                "torch's BatchNorm1d cannot train on one row",
            )
        return ()

    def step_estimate(self) -> dict[str, int]:
        return clip_step_estimate(self.config, self.train_config.batch_size)

    def step_flops(self) -> int:
        return clip_step_flops(self.config.audio, self.config.video, self.train_config.batch_size)


def clip_run_of(configs: dict) -> ClipRun:
    """The kind of a run record's ``config``."""
    return ClipRun(
        clip_config_from_dict(configs["model"]), train_config_from_dict(configs["train"])
    )


def train_clip_run(
    run_dir, config: ClipConfig, train_config: TrainConfig, train_data, val_data, **options
) -> dict:
    """``jaxclip.train.run.train_run`` of an AV-CLIP run; returns the final train state."""
    return train_run(ClipRun(config, train_config), run_dir, train_data, val_data, **options)


def load_clip_run(run_dir) -> tuple[ClipConfig, TrainConfig, dict, dict]:
    """(config, train_config, final train state, run record) of a finished CLIP run."""
    kind, state, record = load_run(run_dir, KIND, clip_run_of)
    return kind.config, kind.train_config, state, record


MIN_ROWS_PER_DEVICE = 2  # BatchNorm's training statistics need two rows.
LOGIT_COPIES = 4  # The loss's logits, both softmaxes and their gradient, each batch x batch.


def clip_step_estimate(config: ClipConfig, batch_size: int) -> dict[str, int]:
    """``jaxclip.memory.step_estimate`` of the two mapping nets and the loss's logits."""
    nets = (config.audio, config.video)
    matrices = [
        (widths[i], widths[i + 1])
        for widths in (net.widths() for net in nets)
        for i in range(len(widths) - 1)
    ]
    vectors = sum(2 * net.in_dim for net in nets) + 1  # BatchNorm scales and shifts; the scale.
    logits = LOGIT_COPIES * FLOAT_BYTES * batch_size * batch_size
    return step_estimate(matrices, vectors, batch_size, logits)


def check_clip_batch(batch_size: int, devices: int) -> None:
    """Refuses, before compiling, a batch that leaves a device fewer than two rows."""
    if batch_size < MIN_ROWS_PER_DEVICE * devices:
        per = f" per device ({devices} devices)" if devices > 1 else ""
        raise UserInputError(
            f"{field('batch_size')} {batch_size}: BatchNorm needs at least {MIN_ROWS_PER_DEVICE} "
            f"rows{per} to train; use {field('batch_size')} {MIN_ROWS_PER_DEVICE * devices} or "
            "more"
        )


def small_variant(config: ClipConfig, **mapping_fields) -> ClipConfig:
    """The same config with both mapping nets changed alike (e.g. hidden_dim, num_layers)."""
    return dataclasses.replace(
        config,
        audio=dataclasses.replace(config.audio, **mapping_fields),
        video=dataclasses.replace(config.video, **mapping_fields),
    )


def clip_step_flops(audio, video, batch_size: int) -> int:
    """One AV-CLIP step: both mapping networks on the batch, and the B x B logits (forward
    2·B²·D, their two gradients as much again each)."""
    towers = tower_products(audio.widths()) + tower_products(video.widths())
    logits = 3 * 2 * batch_size * batch_size * audio.out_dim
    return batch_size * towers + logits
