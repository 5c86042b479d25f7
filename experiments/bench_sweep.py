"""``steve-audio bench sweep``: K = 4 AV-CLIP configs vmapped in one program against the same 4
trained one after another, at the paper's size (1024 wide, 10 layers) and at a small one (256
wide, 4 layers). Each contender times whole epochs of ``--steps`` steps at ``--batch-size``,
after compiling; rounds alternate, medians are reported. A trial here is one epoch.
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
    runs = []
    for settings in trials:
        config, train_config = clip_configs(settings)
        state = init_clip_train_state(config, train_config)
        run_epoch = make_clip_epoch_fn(config, train_config)
        runs.append([run_epoch.lower(state, data).compile(), state])

    def one_round() -> float:
        started = time.perf_counter()
        for run in runs:
            run[1], metrics = run[0](run[1], data)
            jax.block_until_ready(metrics)
        return time.perf_counter() - started

    return one_round


def _vmapped(trials, data):
    states = [init_clip_train_state(*clip_configs(s)) for s in trials]
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *states)
    hyper = {k: jnp.asarray([s[k] for s in trials]) for k in CLIP_TRACED}
    limits = jnp.full((len(trials),), 10**9, jnp.int32)
    step = jax.jit(group_epoch_fn(clip_group_body(trials[0])), donate_argnums=0)
    holder = {"state": stacked, "epoch": 1}
    compiled = step.lower(stacked, hyper, limits, jnp.int32(1), data).compile()

    def one_round() -> float:
        started = time.perf_counter()
        holder["state"], metrics = compiled(
            holder["state"], hyper, limits, jnp.int32(holder["epoch"]), data
        )
        jax.block_until_ready(metrics)
        holder["epoch"] += 1
        return time.perf_counter() - started

    return one_round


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
    for label, (hidden, layers) in SIZES.items():
        trials = [
            _settings(lr, hidden, layers, batch_size, args.precision) for lr in LEARNING_RATES
        ]
        contenders = {"sequential": _sequential(trials, data), "vmapped": _vmapped(trials, data)}
        times = {name: [] for name in contenders}
        for _ in range(args.rounds):
            for name, one_round in contenders.items():
                times[name].append(one_round())
        rates = {name: 3600 * len(trials) / statistics.median(t) for name, t in times.items()}
        print(
            f"  {label:<18} {rates['sequential']:>20.0f} {rates['vmapped']:>17.0f} "
            f"{rates['vmapped'] / rates['sequential']:>6.2f}x"
        )
    return 0
