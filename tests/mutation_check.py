"""Plants known bugs one at a time and reports which ones the tests let through.

Not part of ``make test``: ``make mutate`` (or ``python tests/mutation_check.py [-k TEXT]``)
is for whoever changes the code a mutation touches. Each mutation names the file, a pattern
that must occur in it exactly once, its replacement, and the tests to run; the file is
restored after each run, whatever happens.
"""

import argparse
import dataclasses
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAIRING = ("tests/test_pairing.py", "tests/test_dataset.py")
SCALE = ("tests/test_dataset_scale.py",)


@dataclasses.dataclass(frozen=True)
class Mutation:
    name: str
    path: str
    pattern: str
    replacement: str
    tests: tuple[str, ...] = PAIRING


def family(prefix: str, rows) -> tuple[Mutation, ...]:
    """Mutations named ``prefix: NAME`` from rows of (name, path, pattern, replacement, tests)."""
    return tuple(Mutation(f"{prefix}: {name}", *rest) for name, *rest in rows)


AUDIO_OFFSET = "for offset in np.round(starts[begin : begin + self.batch_size] * SAMPLE_RATE)"
MUTATIONS = (
    Mutation(
        "audio window shifted by 0.25 s",
        "policy_bridge/dataset/window_encoder.py",
        AUDIO_OFFSET,
        AUDIO_OFFSET.replace("SAMPLE_RATE)", "SAMPLE_RATE + 4000)"),
    ),
    Mutation(
        "audio offsets at 44.1 kHz",
        "policy_bridge/dataset/window_encoder.py",
        AUDIO_OFFSET,
        AUDIO_OFFSET.replace("SAMPLE_RATE)", "44100)"),
    ),
    Mutation(
        "MineCLIP's mean and std swapped",
        "policy_bridge/models/mineclip_model.py",
        "torch.tensor(MINECLIP_MEAN).view(1, 3, 1, 1), False)",
        "torch.tensor(MINECLIP_STD).view(1, 3, 1, 1), False)",
        ("tests/test_mineclip.py",),
    ),
    Mutation(
        "MineCLIP's mean in BGR order",
        "policy_bridge/models/mineclip_model.py",
        "MINECLIP_MEAN = (0.3331, 0.3245, 0.3051)",
        "MINECLIP_MEAN = (0.3051, 0.3245, 0.3331)",
        ("tests/test_mineclip.py",),
    ),
    Mutation(
        "a decode worker's frames reach the encoder out of order",
        "policy_bridge/dataset/decode.py",
        "yield from zip(ticks.tolist(), frames, strict=True)",
        "yield from zip(ticks.tolist(), frames[::-1], strict=True)",
        SCALE,
    ),
    *family(
        "build",
        (
            (
                "decode workers outlive a killed build",
                "policy_bridge/dataset/decode.py",
                "    threading.Thread(target=watch, daemon=True).start()",
                "    pass",
                (f"{SCALE[0]}::test_decode_workers_exit_when_the_build_is_killed",),
            ),
            (
                "a decode worker's queue unbounded",
                "policy_bridge/dataset/decode.py",
                "context.Queue(maxsize=QUEUE_MESSAGES)",
                "context.Queue()",
                (f"{SCALE[0]}::test_a_stalled_encoder_leaves_each_worker_queue_bounded",),
            ),
            (
                "torch's advice shown for a pickle",
                "jaxclip/fileio.py",
                "    if unsafe:",
                "    if False:",
                ("tests/test_cli_clip.py::test_object_arrays_and_pickles_are_refused",),
            ),
        ),
    ),
)


RNG = ("tests/test_rng_streams.py",)
TRIALS = "tests/test_trials.py"
RECIPE = ("tests/test_recipe.py",)
PRECISION = ("tests/test_precision.py",)
UPDATE = "        params = apply_updates(params, updates)\n    # A select"
FIRST_LAYER = (
    '    for layer in params["layers"]:\n'
    "        h = apply_equalized_linear(layer, h, lr_multiplier, precision)"
)
ORIGINAL_DRAWS = (
    "    rng = np.random.default_rng(seed)\n"
    '    results = {"loss": [], "a2v": [], "v2a": []}\n'
    "    for _ in range(ORIGINAL_TEST_DRAWS):\n"
)
TRAINING_MUTATIONS = (
    Mutation(
        "a group over several devices: the hyperparameters replicated, not split by trial",
        "jaxclip/train/trials.py",
        "        jax.device_put(hyper, by_trial),",
        "        jax.device_put(hyper, replicated),",
        (
            f"{TRIALS}::test_a_group_at_once_over_two_devices_splits_its_trials_and_trains_as_one_device",
        ),
    ),
    Mutation(
        "prior: the run's key as every step's noise key",
        "prior/training.py",
        "params, batch, key, config, objective, mask, precision, groups, beta",
        'params, batch, state["key"], config, objective, mask, precision, groups, beta',
        RNG,
    ),
    Mutation(
        "prior, original validation: one z for every batch of an epoch",
        "prior/training.py",
        "params, batch, jax.random.fold_in(epoch_key, index), config, objective",
        "params, batch, jax.random.fold_in(epoch_key, 0), config, objective",
        RNG,
    ),
    Mutation(
        "CLIP original test: the RNG re-seeded for each of the 10 draws",
        "jaxclip/clip/training.py",
        ORIGINAL_DRAWS,
        ORIGINAL_DRAWS.replace("    rng = np.random.default_rng(seed)\n", "")
        + "        rng = np.random.default_rng(seed)\n",
        RNG,
    ),
    Mutation(
        "CLIP per-epoch 1200-row test: the epoch left out of the seed",
        "jaxclip/clip/run.py",
        'seed = (self.train_config.seed, int(state["epoch"]))',
        "seed = (self.train_config.seed, 0)",
        RNG,
    ),
    Mutation(
        "masked top-1: the mask on the wrong axis",
        "jaxclip/clip/loss.py",
        "jnp.expand_dims(mask, 1 - axis)",
        "jnp.expand_dims(mask, axis)",
        ("tests/test_loss.py",),
    ),
    Mutation(
        "a partial batch of 2 rows dropped",
        "jaxclip/clip/training.py",
        "MIN_PARTIAL_CLIP_ROWS = 2",
        "MIN_PARTIAL_CLIP_ROWS = 3",
        RECIPE,
    ),
    Mutation(
        "bf16: master weights rounded to bf16 after each step",
        "jaxclip/clip/training.py",
        UPDATE,
        UPDATE.replace(
            "\n    # A select",
            '\n        if precision == "bf16":\n'
            "            params = jax.tree.map(lambda p: p.astype(jnp.bfloat16).astype(p.dtype),"
            " params)\n    # A select",
        ),
        PRECISION,
    ),
    Mutation(
        "bf16: the first layer's input gradient dropped",
        "jaxclip/nn/mapping.py",
        FIRST_LAYER,
        '    for index, layer in enumerate(params["layers"]):\n'
        '        h = jax.lax.stop_gradient(h) if index == 0 and precision == "bf16" else h\n'
        "        h = apply_equalized_linear(layer, h, lr_multiplier, precision)",
        PRECISION,
    ),
    Mutation(
        "sweep results: status against the base epochs",
        "experiments/sweep/run.py",
        'row["epochs_done"], settings["epochs"], told',
        'row["epochs_done"], spec["base"]["epochs"], told',
        ("tests/test_sweep.py",),
    ),
    Mutation(
        "sweep results: final_* from the first epoch",
        "experiments/sweep/run.py",
        'row[f"final_{metric}"] = values[-1] if values else None',
        'row[f"final_{metric}"] = values[0] if values else None',
        ("tests/test_sweep.py",),
    ),
    Mutation(
        "masked BatchNorm: the variance over every row",
        "jaxclip/nn/layers.py",
        "var = jnp.sum(jnp.square(x - mean) * weights, axis=0) / n",
        "var = jnp.mean(jnp.square(x - mean), axis=0)",
        RECIPE,
    ),
    Mutation(
        "original recipe: one optimizer step per batch",
        "jaxclip/clip/run.py",
        "steps_per_batch = self.train_config.rules().clip_steps_per_batch",
        "steps_per_batch = 1",
        RECIPE,
    ),
    Mutation(
        "prior KL: the sign of the log-variance term",
        "prior/loss.py",
        "-0.5 * jnp.sum(1 + logvar - jnp.square(mu) - jnp.exp(logvar), axis=-1)",
        "-0.5 * jnp.sum(1 - logvar - jnp.square(mu) - jnp.exp(logvar), axis=-1)",
        ("tests/test_prior.py", "tests/test_recipe.py"),
    ),
    Mutation(
        "export: the prior's weights transposed",
        "policy_bridge/export.py",
        'f"{part}.{PRIOR_INDEX[name]}.{leaf}": np.asarray(value)',
        'f"{part}.{PRIOR_INDEX[name]}.{leaf}": np.asarray(value).T',
        ("tests/test_export.py",),
    ),
)
ALL_MUTATIONS = MUTATIONS + TRAINING_MUTATIONS


def run(mutation: Mutation) -> bool:
    """True when some test fails with the mutation in place."""
    path = ROOT / mutation.path
    original = path.read_text()
    if original.count(mutation.pattern) != 1:
        raise SystemExit(f"{mutation.name}: the pattern is not in {mutation.path} exactly once")
    path.write_text(original.replace(mutation.pattern, mutation.replacement))
    try:
        command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider"]
        result = subprocess.run([*command, *mutation.tests], cwd=ROOT, capture_output=True)
    finally:
        path.write_text(original)
    return result.returncode != 0


def main() -> int:
    # A kill (SIGTERM) unwinds like Ctrl-C, so the ``finally`` restores the mutated file.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-k", default="", help="only mutations whose name contains this")
    chosen = [m for m in ALL_MUTATIONS if parser.parse_args().k.lower() in m.name.lower()]
    survivors = []
    for mutation in chosen:
        caught = run(mutation)
        print(f"{'caught  ' if caught else 'SURVIVED'}  {mutation.name}", flush=True)
        survivors += [] if caught else [mutation.name]
    print(f"{len(chosen) - len(survivors)} caught, {len(survivors)} survived")
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
