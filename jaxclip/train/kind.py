"""What the training engine asks of a kind of run, the AV-CLIP or the prior.

A kind is its model's configs bound together (a frozen dataclass in ``jaxclip.clip.run`` and
``prior.training``). The engine (``jaxclip.train.run``, ``jaxclip.train.epoch``, the sweep's
``jaxclip.train.trials``) knows nothing else of a model: a new kind of run implements this
once and trains, resumes, sweeps and records like the others.
"""

import functools
from collections.abc import Callable
from typing import Protocol

from jaxclip.nn.optim import make_optimizer
from jaxclip.train.config import TrainConfig
from jaxclip.train.settings import SettingsTable


class RunKind(Protocol):
    name: str  # The run record's ``kind``: "clip", "prior".
    # Its settings (``jaxclip.train.settings``): flags, sweep keys, ``hyper_of``, groups.
    settings: SettingsTable
    train_config: TrainConfig
    # The smallest trailing partial batch the recipe trains (where it trains one at all).
    min_partial_rows: int
    # What to lower when one step does not fit: the settings, marked with errors.field.
    advice: str

    def init_state(self) -> dict:
        """The state at epoch 0: everything a checkpoint holds, with ``key`` and ``epoch``."""

    def hyper_of(self) -> dict:
        """The settings a program takes as traced inputs, by name, at this run's values
        (``DeclaredSettings`` reads them from ``settings``)."""

    def make_step(self, hyper: dict, batch_sharding=None) -> Callable:
        """``step(state, batch, key, mask=None) -> (state, metrics)``, reading the traced
        ``hyper`` (the keys of ``hyper_of``) in place of the configs' values."""

    def evaluate(self, state: dict, val_data: dict) -> dict:
        """The epoch's validation metrics, each named ``val_...``, as host floats."""

    def describe(self, state: dict) -> dict:
        """Extra per-epoch fields of ``metrics.jsonl`` (the AV-CLIP's logit scale)."""

    def record(self, train_data: dict) -> dict:
        """The kind's part of ``run.json``: ``config`` (what must match on resume) and any
        fields its evaluation needs later."""

    def select_best(self, has_validation: bool) -> str | None:
        """The metric ``best.npz`` minimises; None keeps ``last`` only."""

    def check(self, train_data: dict, devices: int) -> tuple[str, ...]:
        """Refuses (``UserInputError``) what cannot train on ``devices``; returns warnings."""

    def step_estimate(self) -> dict[str, int]:
        """One step's memory (``jaxclip.memory.step_estimate``)."""

    def step_flops(self) -> int:
        """One step's floating-point work (``jaxclip.train.work``)."""


def bind_step(step_fn: Callable, train_config: TrainConfig, hyper: dict, **fixed) -> Callable:
    """``step_fn(state, batch, key, mask=None)`` of a run: its AdamW reading ``lr`` and
    ``weight_decay`` from the traced ``hyper`` (``jaxclip.nn.optim.make_optimizer``), the
    step's own traced settings given as ``traced``, the run's matmul inputs' ``precision``,
    and the model's constants ``fixed``."""
    return functools.partial(
        step_fn,
        optimizer=make_optimizer(train_config.optim, hyper),
        precision=train_config.precision,
        traced=hyper,
        **fixed,
    )
