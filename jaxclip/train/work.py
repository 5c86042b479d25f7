"""A training step's floating-point work, counted from the layer shapes: the products only (2
FLOPs a multiply-add), forward and backward. The benches compare it with the rate a step
reached; a sweep picks its layout by it (``jaxclip.train.cpu_layout.in_turn_for``)."""

import dataclasses
import itertools


@dataclasses.dataclass(frozen=True)
class DenseLayer:
    """One dense layer's products for a sample: ``inputs -> outputs``, with a gradient reaching
    the first ``gradient_inputs`` of its input columns (0 where the whole input is data)."""

    inputs: int
    outputs: int
    gradient_inputs: int

    def flops(self) -> int:
        """Its forward product, its weight gradient (as large), and its input gradient for the
        columns that need one."""
        return 2 * self.outputs * (2 * self.inputs + self.gradient_inputs)


def tower_layers(widths: list[int], input_needs_gradient: bool = False) -> list[DenseLayer]:
    """The layers of a stack ``widths[0] -> ... -> widths[-1]``: each one's input needs a
    gradient, except the first's when its input is data."""
    return [
        DenseLayer(a, b, a if index or input_needs_gradient else 0)
        for index, (a, b) in enumerate(itertools.pairwise(widths))
    ]


def tower_products(widths: list[int], input_needs_gradient: bool = False) -> int:
    """FLOPs per sample of ``tower_layers``, forward and backward."""
    return sum(layer.flops() for layer in tower_layers(widths, input_needs_gradient))


def clip_step_flops(audio, video, batch_size: int) -> int:
    """One AV-CLIP step: both mapping networks on the batch, and the B x B logits (forward
    2·B²·D, their two gradients as much again each)."""
    towers = tower_products(audio.widths()) + tower_products(video.widths())
    logits = 3 * 2 * batch_size * batch_size * audio.out_dim
    return batch_size * towers + logits


def prior_layers(config) -> list[DenseLayer]:
    """The CVAE's layers. Encoder [visual ‖ condition] -> hidden -> hidden -> (mu, logvar): its
    input is data. Decoder [z ‖ condition] -> hidden -> hidden -> visual: the gradient reaches
    z through its first layer, never the condition."""
    hidden, latent = config.hidden_dim, config.latent_dim
    encoder = tower_layers([config.input_dim + config.condition_dim, hidden, hidden, 2 * latent])
    first = DenseLayer(latent + config.condition_dim, hidden, latent)
    rest = tower_layers([hidden, hidden, config.input_dim], input_needs_gradient=True)
    return [*encoder, first, *rest]


def prior_step_flops(config, batch_size: int) -> int:
    """One CVAE step: ``prior_layers`` on the batch."""
    return batch_size * sum(layer.flops() for layer in prior_layers(config))
