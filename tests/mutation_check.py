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
IDENTITY = ("tests/test_build_identity.py",)
TIMELINE = ("tests/test_timeline.py",)
PINS = ("tests/test_mutation_pins.py",)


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
CHANNEL_MEAN = "return data.mean(axis=0).astype(np.float32)"
LINEAR = 'flags = {"linear": cv2.INTER_LINEAR,'
MUTATIONS = (
    Mutation(
        "audio window shifted by 0.25 s",
        "policy_bridge/dataset/window_encoder.py",
        AUDIO_OFFSET,
        AUDIO_OFFSET.replace("SAMPLE_RATE)", "SAMPLE_RATE + 4000)"),
    ),
    Mutation(
        "the skip applied to the audio only",
        "policy_bridge/dataset/decode.py",
        "PreparedVideo(audio.waveform, starts, ticks, video.origin_s, streams)",
        "PreparedVideo(audio.waveform, starts, ticks, video.origin_s - settings.skip_seconds, "
        "streams)",
    ),
    Mutation(
        "audio offsets at 44.1 kHz",
        "policy_bridge/dataset/window_encoder.py",
        AUDIO_OFFSET,
        AUDIO_OFFSET.replace("SAMPLE_RATE)", "44100)"),
    ),
    Mutation(
        "resampling to 16001 Hz",
        "policy_bridge/media/audio_io.py",
        "av.AudioResampler(rate=SAMPLE_RATE)",
        "av.AudioResampler(rate=SAMPLE_RATE + 1)",
    ),
    Mutation(
        "the left channel only",
        "policy_bridge/media/audio_io.py",
        CHANNEL_MEAN,
        "return data[0].astype(np.float32)",
    ),
    Mutation(
        "PyAV's mono downmix, (L + R) / sqrt(2)",
        "policy_bridge/media/audio_io.py",
        CHANNEL_MEAN,
        "return (data.sum(axis=0) / np.sqrt(data.shape[0])).astype(np.float32)",
    ),
    Mutation(
        "INTER_AREA for linear",
        "policy_bridge/media/video.py",
        LINEAR,
        LINEAR.replace("INTER_LINEAR", "INTER_AREA"),
    ),
    Mutation(
        "INTER_NEAREST for linear",
        "policy_bridge/media/video.py",
        LINEAR,
        LINEAR.replace("INTER_LINEAR", "INTER_NEAREST"),
    ),
    Mutation(
        "BGR frames",
        "policy_bridge/media/video.py",
        'to_ndarray(format="rgb24")',
        'to_ndarray(format="bgr24")',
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
        "audio placed from its first sample, not its time",
        "policy_bridge/media/audio_io.py",
        "            stamp = round((float(frame.time) - origin) * rate)",
        "            stamp = position if position is not None else 0",
    ),
    Mutation(
        "holes in the audio collapse",
        "policy_bridge/media/audio_io.py",
        "    if stamp - position > tolerance:",
        "    if False:",
    ),
    Mutation(
        "windows over a hole kept",
        "policy_bridge/media/windows.py",
        "    return starts[~hit], starts[hit]",
        "    return starts, starts[hit]",
    ),
    Mutation(
        "round instead of floor frame sampling",
        "policy_bridge/media/windows.py",
        "return np.linspace(0, WINDOW_TICKS - 1, FRAMES_PER_WINDOW, dtype=np.int64)",
        "return np.round(np.linspace(0, WINDOW_TICKS - 1, FRAMES_PER_WINDOW)).astype(np.int64)",
    ),
    Mutation(
        "video timed from its own first frame",
        "policy_bridge/media/video.py",
        "        origin = container_origin(container) if origin_s is None else origin_s\n",
        "        origin = container_origin(container) if origin_s is None else origin_s\n"
        "        origin += probe_video(path).span.start_s\n",
    ),
    Mutation(
        "a decode worker's frames reach the encoder out of order",
        "policy_bridge/dataset/decode.py",
        "yield from zip(ticks.tolist(), frames, strict=True)",
        "yield from zip(ticks.tolist(), frames[::-1], strict=True)",
        SCALE,
    ),
    Mutation(
        "a copy in another shard keeps its rows in the merge",
        "policy_bridge/dataset/merge.py",
        'if first_episode == source["episode"]:',
        'if first_episode == source["episode"] or source["status"] == DONE:',
        SCALE,
    ),
    *family(
        "build",
        (
            (
                "a shard beside another build's shards is not refused",
                "policy_bridge/dataset/manifest.py",
                "        refuse_other_builds(out, manifest, name)\n",
                "        pass\n",
                (f"{SCALE[0]}::test_a_shard_of_another_build_is_refused_before_it_writes",),
            ),
            (
                "the video lists not compared",
                "policy_bridge/dataset/build_identity.py",
                'return f"videos: {detail}" if detail else None',
                "return None",
                IDENTITY + (f"{SCALE[0]}::test_the_merge_compares_the_video_lists_themselves",),
            ),
            (
                "the encoders not compared",
                "policy_bridge/dataset/build_identity.py",
                '("encoders", there["encoders"], now["encoders"]),',
                '("encoders", now["encoders"], now["encoders"]),',
                IDENTITY
                + (f"{SCALE[0]}::test_a_shard_of_another_build_is_refused_before_it_writes",),
            ),
            (
                "only the first shard file checked by the merge",
                "policy_bridge/dataset/merge.py",
                "    for source in done:\n        problem = shard_problem(",
                "    for source in done[:1]:\n        problem = shard_problem(",
                (
                    f"{SCALE[0]}::test_the_merge_checks_every_shard_file_and_the_rerun_rebuilds_a_short_array",
                ),
            ),
            (
                "arrays of unequal length pass",
                "jaxclip/data/dataset_dir.py",
                "    if len(set(lengths.values())) > 1:",
                "    if len(set(lengths.values())) > 2:",
                IDENTITY,
            ),
            (
                "an empty shard writes no manifest",
                "policy_bridge/dataset/build.py",
                "            write_json_atomic(out / shard.manifest_name, manifest)",
                "            _pending(manifest) and write_json_atomic(out / shard.manifest_name,"
                " manifest)",
                (
                    f"{SCALE[0]}::test_empty_shards_write_their_manifest_and_the_merge_equals_one_process",
                ),
            ),
            (
                "links to folders not followed",
                "policy_bridge/dataset/sources.py",
                "return entry.is_dir(follow_symlinks=True)",
                "return entry.is_dir(follow_symlinks=False)",
                IDENTITY,
            ),
            (
                "a link loop not told from a repeat",
                "policy_bridge/dataset/sources.py",
                "        if real in ancestors:",
                "        if False:",
                IDENTITY,
            ),
            (
                "decode workers outlive a killed build",
                "policy_bridge/dataset/decode.py",
                "    threading.Thread(target=_exit_with_parent, daemon=True).start()",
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
                "no held frames: every gap over a period is a hole",
                "policy_bridge/media/timeline.py",
                "    limit = max(period + HOLE_SECONDS, held_frame_seconds)",
                "    limit = period + HOLE_SECONDS",
                IDENTITY,
            ),
            (
                "the held-frame limit exclusive",
                "policy_bridge/media/timeline.py",
                "        if after - before > limit",
                "        if after - before >= limit",
                IDENTITY,
            ),
            (
                "skips and copies counted as done",
                "policy_bridge/dataset/build.py",
                '    done = sum(s["status"] == DONE for s in manifest["sources"])',
                '    done = len(manifest["sources"]) - len(pending)',
                (
                    "tests/test_dataset_reliability.py::test_a_resumed_build_counts_only_videos_built_as_done",
                ),
            ),
            (
                "a typed --shard-index 0 taken as untyped by the merge",
                "experiments/cli/dataset.py",
                "    return value is not None and value is not False",
                "    return value not in (None, False)",
                (f"{SCALE[0]}::test_the_merge_refuses_options_only_a_build_reads",),
            ),
            (
                "a merge --out with foreign files accepted",
                "policy_bridge/dataset/merge.py",
                "        if foreign:",
                "        if False:",
                (f"{SCALE[0]}::test_the_merge_refuses_an_out_holding_files_it_does_not_write",),
            ),
            (
                "unordered channel layouts named by count",
                "policy_bridge/media/audio_io.py",
                '    if layout.name == f"{count} channels":',
                "    if False:",
                IDENTITY,
            ),
            (
                "a rotated video not warned of",
                "policy_bridge/dataset/build.py",
                "            if rotation:",
                "            if False:",
                (
                    "tests/test_pairing.py::test_a_rotated_video_is_recorded_warned_of_and_used_as_stored",
                ),
            ),
            (
                "a rotation read as 0",
                "policy_bridge/media/video.py",
                "            return round(frame.rotation) % 360",
                "            return 0",
                (
                    "tests/test_pairing.py::test_a_rotated_video_is_recorded_warned_of_and_used_as_stored",
                ),
            ),
            (
                "torch's advice shown for a pickle",
                "jaxclip/fileio.py",
                "    if unsafe:",
                "    if False:",
                ("tests/test_cli_clip.py::test_object_arrays_and_pickles_are_refused",),
            ),
            (
                "an old manifest read as built with held frames",
                "policy_bridge/dataset/build_identity.py",
                '"held_frame_seconds": 0.0}',
                '"held_frame_seconds": 0.25}',
                IDENTITY,
            ),
        ),
    ),
    *family(
        "kinds",
        (
            (
                "the container's start_time read in milliseconds",
                "policy_bridge/media/timeline.py",
                "start / 1_000_000",
                "start / 1_000",
                TIMELINE
                + (
                    "tests/test_pairing.py::test_a_container_that_starts_at_ten_seconds_is_timed_from_its_start",
                ),
            ),
            (
                "the audio hole threshold at 100 ms",
                "policy_bridge/media/timeline.py",
                "HOLE_SECONDS = 0.020",
                "HOLE_SECONDS = 0.100",
                ("tests/test_pairing.py::test_audio_gaps_past_20_ms_are_holes",),
            ),
            (
                "packets flagged discard shown",
                "policy_bridge/media/video.py",
                "if p.pts is not None and p.size and not p.is_discard]",
                "if p.pts is not None and p.size]",
                TIMELINE,
            ),
            (
                "overlapping audio packets appended",
                "policy_bridge/media/audio_io.py",
                "    if position - stamp > tolerance:\n        return Placement(",
                "    if False:\n        return Placement(",
                (
                    "tests/test_pairing.py::test_overlapping_audio_packets_keep_the_samples_already_placed",
                ),
            ),
            (
                "audio before the origin kept",
                "policy_bridge/media/audio_io.py",
                "return Placement(trim=max(-stamp, 0), silence=max(stamp, 0))",
                "return Placement(trim=0, silence=max(stamp, 0))",
                TIMELINE,
            ),
            (
                "the earliest stream's start binds the first window",
                "policy_bridge/media/windows.py",
                "    begin = max(span.start_s for span in spans)",
                "    begin = min(span.start_s for span in spans)",
                (
                    "tests/test_pairing.py::test_a_stream_that_starts_after_the_skip_binds_the_first_window",
                ),
            ),
            (
                "no jitter tolerance",
                "policy_bridge/media/audio_io.py",
                "    return math.ceil(tick) + 1",
                "    return 0",
                TIMELINE,
            ),
            (
                "a failure mid-video taken as the video's end",
                "policy_bridge/dataset/decode.py",
                '            if kind == "skipped":\n                raise MediaError(payload)',
                '            if kind == "skipped":\n                return',
                (
                    "tests/test_mutation_pins.py::test_a_worker_that_fails_mid_video_skips_the_video_not_ends_it",
                ),
            ),
            (
                "split episode counts floored",
                "jaxclip/data/split.py",
                "count = max(1, round(share * len(unique)))",
                "count = max(1, int(share * len(unique)))",
                PINS + ("tests/test_properties.py",),
            ),
            (
                "the TensorBoard purge only from epoch 3 on",
                "jaxclip/train/scalars.py",
                "return first_epoch if first_epoch > 1 else None",
                "return first_epoch if first_epoch > 2 else None",
                PINS,
            ),
            (
                "CPU devices' shares of host memory not summed",
                "jaxclip/memory.py",
                "len(local) if on_cpu else 1, copies)",
                "1, copies)",
                PINS,
            ),
            (
                "activations not split over the devices",
                "jaxclip/memory.py",
                'estimate["activations"] // devices',
                'estimate["activations"]',
                PINS,
            ),
            (
                "ties counted in the query's favour",
                "jaxclip/nn/retrieval.py",
                "return jnp.sum(similarities >= true_scores[:, None], axis=1)",
                "return 1 + jnp.sum(similarities > true_scores[:, None], axis=1)",
                ("tests/test_properties.py",),
            ),
            (
                "the last partial chunk dropped",
                "jaxclip/train/chunked.py",
                "for start in range(0, num_rows, chunk_size):",
                "for start in range(0, num_rows - num_rows % chunk_size or 1, chunk_size):",
                ("tests/test_properties.py",),
            ),
        ),
    ),
)


RNG = ("tests/test_rng_streams.py",)
SWEEP_SETTINGS = ("tests/test_sweep_hyperparameters.py",)
RECIPE = ("tests/test_recipe.py",)
PRECISION = ("tests/test_precision.py",)
ADAM_DIRECTION = "m / (jnp.sqrt(v) / bias_correction2_sqrt + eps) / bias_correction1"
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
        "sweep: weight decay not traced (every trial gets its group's first)",
        "jaxclip/nn/optim.py",
        'hyper.get("weight_decay", optim.weight_decay),',
        "optim.weight_decay,",
        SWEEP_SETTINGS,
    ),
    Mutation(
        "sweep results: status against the base epochs",
        "experiments/sweep/run.py",
        'row["epochs_done"], settings["epochs"])',
        'row["epochs_done"], spec["base"]["epochs"])',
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
        "host streaming: the partial batch keyed by the last chunk's index",
        "jaxclip/train/host_epoch.py",
        "state, batch, step_key, num_batches, self.hyper, partial_rows",
        "state, batch, step_key, index, self.hyper, partial_rows",
        ("tests/test_streaming.py",),
    ),
    Mutation(
        "device data: the partial batch reuses the last full step's key",
        "jaxclip/train/recipe.py",
        "state, batch, mask, jax.random.fold_in(step_key, num_batches)",
        "state, batch, mask, jax.random.fold_in(step_key, num_batches - 1)",
        ("tests/test_streaming.py",),
    ),
    Mutation(
        "AdamW: eps inside the square root",
        "jaxclip/nn/optim.py",
        ADAM_DIRECTION,
        "m / jnp.sqrt(v / bias_correction2_sqrt**2 + eps) / bias_correction1",
        ("tests/test_optim.py",),
    ),
    Mutation(
        "AdamW: no first-moment bias correction",
        "jaxclip/nn/optim.py",
        ADAM_DIRECTION,
        ADAM_DIRECTION.replace(" / bias_correction1", ""),
        ("tests/test_optim.py",),
    ),
    Mutation(
        "AdamW: the decay added before Adam's scaling (L2, not decoupled)",
        "jaxclip/nn/optim.py",
        "        scale_by_adam(b1, b2, eps),\n        add_decayed_weights(weight_decay, mask),",
        "        add_decayed_weights(weight_decay, mask),\n        scale_by_adam(b1, b2, eps),",
        ("tests/test_optim.py",),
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
