"""A kind of run that is only a given step, for the tests of the epoch itself."""

import dataclasses
from collections.abc import Callable

from jaxclip.train.config import TrainConfig


@dataclasses.dataclass(frozen=True)
class StepKind:
    """What ``jaxclip.train.epoch`` asks of a kind, around ``step`` and no hyperparameters."""

    step: Callable
    train_config: TrainConfig
    min_partial_rows: int = 1

    def hyper_of(self) -> dict:
        return {}

    def make_step(self, hyper: dict, batch_sharding=None) -> Callable:
        return self.step
