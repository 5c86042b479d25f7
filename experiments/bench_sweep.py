"""``steve-audio bench sweep``: K = 4 AV-CLIP configs vmapped in one program against the same 4
trained one after another, at the paper's size (1024 wide, 10 layers) and at a small one (256
wide, 4 layers). Each contender times whole epochs of ``--steps`` steps at ``--batch-size``,
after compiling; rounds alternate, medians are reported. A trial here is one epoch.

Each sequential config compiles its own program (its hyperparameters are constants of its
trace), where the group compiles once, so the compile times are measured too, and a second
table projects whole trials of ``TRIAL_EPOCHS`` epochs: compile plus that many epochs.
"""

import statistics
import time

import jax
import jax.numpy as jnp

from experiments.sweep_kinds import CLIP_TRACED, clip_configs, clip_group_body
from experiments.sweep_spec import CLIP_SETTINGS
from jaxclip.clip_training import init_clip_train_state, make_clip_epoch_fn
from jaxclip.sweep import group_epoch_fn
from jaxclip.synth import synthesize

LEARNING_RATES = (3e-4, 1e-3, 2e-3, 3e-3)
TRIAL_EPOCHS = 20  # As in the sweep spec's example.
SIZES = {"paper (1024 x 10)": (1024, 10), "small (256 x 4)": (256, 4)}


def _settings(lr, hidden, layers, batch_size, precision):
    base = {name: default for name, (_, default) in CLIP_SETTINGS.items()}
    return {
        **base,
        "lr": lr,
        "hidden_dim": hidden,
        "num_layers": layers,
        "batch_size": batch_size,
        "recipe": "default",
        "precision": precision,
        "checkpoint_every": 10,
    }


def _sequential(trials, data):
    """``(one_round, compile seconds)``: every config compiles its own epoch."""
    runs = []
    started = time.perf_counter()
    for settings in trials:
        config, train_config = clip_configs(settings)
        state = init_clip_train_state(config, train_config)
        run_epoch = make_clip_epoch_fn(config, train_config)
        runs.append([run_epoch.lower(state, data).compile(), state])
    compile_seconds = time.perf_counter() - started

    def one_round() -> float:
        started = time.perf_counter()
        for run in runs:
            run[1], metrics = run[0](run[1], data)
            jax.block_until_ready(metrics)
        return time.perf_counter() - started

    return one_round, compile_seconds


def _vmapped(trials, data):
    """``(one_round, compile seconds)``: the group compiles one program."""
    started = time.perf_counter()
    states = [init_clip_train_state(*clip_configs(s)) for s in trials]
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *states)
    hyper = {k: jnp.asarray([s[k] for s in trials]) for k in CLIP_TRACED}
    limits = jnp.full((len(trials),), 10**9, jnp.int32)
    step = jax.jit(group_epoch_fn(clip_group_body(trials[0])), donate_argnums=0)
    holder = {"state": stacked, "epoch": 1}
    compiled = step.lower(stacked, hyper, limits, jnp.int32(1), data).compile()
    compile_seconds = time.perf_counter() - started

    def one_round() -> float:
        started = time.perf_counter()
        holder["state"], metrics = compiled(
            holder["state"], hyper, limits, jnp.int32(holder["epoch"]), data
        )
        jax.block_until_ready(metrics)
        holder["epoch"] += 1
        return time.perf_counter() - started

    return one_round, compile_seconds


def run_bench_sweep(args) -> int:
    batch_size, steps = args.batch_size, args.steps
    raw = synthesize(batch_size * steps, seed=0)
    data = jax.device_put({"audio": raw["audio"], "video": raw["video"]})
    print(
        f"bench sweep: K = {len(LEARNING_RATES)} configs, batch {batch_size}, {steps} steps an "
        f"epoch, {args.rounds} rounds, --precision {args.precision}, "
        f"{jax.devices()[0].platform}"
    )
    print(f"  {'size':<18} {'sequential trials/h':>20} {'vmapped trials/h':>17} {'ratio':>7}")
    whole = []
    for label, (hidden, layers) in SIZES.items():
        trials = [
            _settings(lr, hidden, layers, batch_size, args.precision) for lr in LEARNING_RATES
        ]
        built = {"sequential": _sequential(trials, data), "vmapped": _vmapped(trials, data)}
        times = {name: [] for name in built}
        for _ in range(args.rounds):
            for name, (one_round, _) in built.items():
                times[name].append(one_round())
        epoch = {name: statistics.median(t) for name, t in times.items()}
        rates = {name: 3600 * len(trials) / seconds for name, seconds in epoch.items()}
        print(
            f"  {label:<18} {rates['sequential']:>20.0f} {rates['vmapped']:>17.0f} "
            f"{rates['vmapped'] / rates['sequential']:>6.2f}x"
        )
        whole.append((label, {name: (built[name][1], epoch[name]) for name in built}))
    print(
        f"whole trials of {TRIAL_EPOCHS} epochs, projected as compile + {TRIAL_EPOCHS} x the "
        "median epoch:"
    )
    header = ("compile s, seq / vmap", "seq trials/h", "vmap trials/h", "ratio")
    print(f"  {'size':<18} {header[0]:>22} {header[1]:>13} {header[2]:>14} {header[3]:>7}")
    for label, parts in whole:
        hours = {name: (c + TRIAL_EPOCHS * e) / 3600 for name, (c, e) in parts.items()}
        rates = {name: len(LEARNING_RATES) / h for name, h in hours.items()}
        compiles = f"{parts['sequential'][0]:.1f} / {parts['vmapped'][0]:.1f}"
        print(
            f"  {label:<18} {compiles:>22} {rates['sequential']:>13.0f} {rates['vmapped']:>14.0f} "
            f"{rates['vmapped'] / rates['sequential']:>6.2f}x"
        )
    return 0
