"""A training step's floating-point work, counted from the layer shapes: the products only (2
FLOPs a multiply-add), forward and backward. Each kind counts its own step from these layers
(``RunKind.step_flops``, beside its memory estimate); the benches compare it with the rate a
step reached, and a sweep picks its layout by it (``jaxclip.train.cpu_layout.in_turn_for``)."""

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
