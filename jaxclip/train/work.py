"""A training step's floating-point work, counted from the layer shapes: the products only (2
FLOPs a multiply-add), forward and backward. The benches compare it with the rate a step
reached; a sweep picks its layout by it (``jaxclip.train.trials.in_turn_for``)."""


def tower_products(widths: list[int], input_needs_gradient: bool = False) -> int:
    """FLOPs per sample of a stack of dense layers ``widths[0] -> ... -> widths[-1]``,
    forward and backward: each layer's forward product, its weight gradient (as large), and
    its input gradient, which the first layer skips when its input is data."""
    layers = [2 * a * b for a, b in zip(widths[:-1], widths[1:], strict=True)]
    input_gradients = layers if input_needs_gradient else layers[1:]
    return 2 * sum(layers) + sum(input_gradients)


def clip_step_flops(audio, video, batch_size: int) -> int:
    """One AV-CLIP step: both mapping networks on the batch, and the B x B logits (forward
    2·B²·D, their two gradients as much again each)."""
    towers = tower_products(audio.widths()) + tower_products(video.widths())
    logits = 3 * 2 * batch_size * batch_size * audio.out_dim
    return batch_size * towers + logits


def prior_step_flops(config, batch_size: int) -> int:
    """One CVAE step. Encoder [visual ‖ condition] -> hidden -> hidden -> (mu, logvar): its
    input is data. Decoder [z ‖ condition] -> hidden -> hidden -> visual: the gradient reaches
    z through its first layer, never the condition."""
    hidden, latent = config.hidden_dim, config.latent_dim
    encoder = tower_products([config.input_dim + config.condition_dim, hidden, hidden, 2 * latent])
    decoder = tower_products([latent + config.condition_dim, hidden, hidden, config.input_dim])
    z_gradient = 2 * latent * hidden
    return batch_size * (encoder + decoder + z_gradient)
