"""``steve-audio bench sweep``: K = 4 AV-CLIP configs trained in one program against the same 4
trained one after another, at the paper's size (1024 wide, 10 layers) and at a small one (256
wide, 4 layers). The group's program is timed in the layouts of ``jaxclip.train.trials``: vmapped
(what a sweep runs on accelerators) and side by side on one device; where the CPU is split into
several devices as the ``sweep`` command splits it (one per core), side by side on each of
them; and in turn: one trial's epoch compiled once, the trials through it one after another.
The last lines name the layout the sweep command picks for each size; then the search row
(``experiments/bench/search.py``). Each contender times
whole epochs of ``--steps`` steps at ``--batch-size``, after compiling; rounds alternate,
medians are reported. A trial here is one epoch. The sequential runs use one device, as
``train-clip`` does.

Each sequential config compiles its own program (its hyperparameters are constants of its
trace), where the group compiles once, so the compile times are measured too, and a second
table projects whole trials of ``TRIAL_EPOCHS`` epochs: compile plus that many epochs.
"""

import functools
import statistics
import time

import jax
import jax.numpy as jnp

from experiments.bench.work import host_peak, peak_line
from experiments.sweep.kinds import group_body, group_inputs, kind_from_settings
from jaxclip.clip.run import CLIP_SETTINGS
from jaxclip.data.synth import synthesize
from jaxclip.train.cpu_layout import MAX_SIDE_BY_SIDE, in_turn_for, side_by_side_for
from jaxclip.train.runners import make_epoch
from jaxclip.train.trials import group_devices, group_epoch_fn, trial_mesh

LEARNING_RATES = (3e-4, 1e-3, 2e-3, 3e-3)
TRIAL_EPOCHS = 20  # As in the sweep spec's example.
SIZES = {"paper (1024 x 10)": (1024, 10), "small (256 x 4)": (256, 4)}


def _settings(lr, hidden, layers, batch_size, precision):
    return {
        **CLIP_SETTINGS.default_values(),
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
        kind = kind_from_settings("clip", settings)
        state, run_epoch = kind.init_state(), make_epoch(kind)
        runs.append([run_epoch.compile_for(state, data), state])
    compile_seconds = time.perf_counter() - started

    def one_round() -> float:
        started = time.perf_counter()
        for run in runs:
            run[1], metrics = run[0](run[1], data)
            jax.block_until_ready(metrics)
        return time.perf_counter() - started

    return one_round, compile_seconds


def _group(trials, data, *, side_by_side: bool, devices):
    """``(one_round, compile seconds)``: the group compiles one program, over ``devices``."""
    started = time.perf_counter()
    mesh = trial_mesh(group_devices(devices, len(trials)))
    stacked, hyper, limits, data = group_inputs("clip", trials, data, mesh, limit=10**9)
    body = group_epoch_fn(group_body("clip", trials[0]), side_by_side=side_by_side, mesh=mesh)
    step = jax.jit(body, donate_argnums=0)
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


def _in_turn(trials, data):
    """``(one_round, compile seconds)``: one trial's epoch compiled once, the trials through
    it one after another (what a sweep runs where a trial fills the CPU)."""
    started = time.perf_counter()
    lanes = [list(group_inputs("clip", [trial], data, None, limit=10**9)) for trial in trials]
    body = group_epoch_fn(group_body("clip", trials[0]), side_by_side=True)
    stacked, hyper, limits, data = lanes[0]
    compiled = jax.jit(body, donate_argnums=0).lower(stacked, hyper, limits, jnp.int32(1), data)
    compiled = compiled.compile()
    compile_seconds = time.perf_counter() - started
    epoch = {"number": 1}

    def one_round() -> float:
        started = time.perf_counter()
        for lane in lanes:
            lane[0], metrics = compiled(lane[0], lane[1], lane[2], jnp.int32(epoch["number"]), data)
            jax.block_until_ready(metrics)
        epoch["number"] += 1
        return time.perf_counter() - started

    return one_round, compile_seconds


def _layouts() -> dict:
    """Layout name -> its builder of ``(one_round, compile seconds)``."""
    devices = jax.devices()
    layouts = {
        "vmapped": functools.partial(_group, side_by_side=False, devices=devices[:1]),
        "side by side": functools.partial(_group, side_by_side=True, devices=devices[:1]),
    }
    if len(devices) > 1:
        layouts[f"{len(devices)} devices"] = functools.partial(
            _group, side_by_side=True, devices=devices
        )
    if devices[0].platform == "cpu":  # Only a CPU's sweep trains trials in turn.
        layouts["in turn"] = _in_turn
    return layouts


def _sweeps_layout(trials) -> str:
    """The layout the ``sweep`` command gives this group here."""
    devices = group_devices(jax.devices(), len(trials))
    if in_turn_for(devices, kind_from_settings("clip", trials[0]).step_flops()):
        return "in turn"
    if not side_by_side_for(devices, len(trials)):
        return "vmapped"
    return f"{len(devices)} devices" if len(devices) > 1 else "side by side"


def run_bench_sweep(args) -> int:
    if args.search != "only":
        _group_tables(args)
    if args.search != "off":
        from experiments.bench.search import run_search_row

        run_search_row(args.rounds)
    return 0


def _group_tables(args) -> None:
    batch_size, steps = args.batch_size, args.steps
    raw = synthesize(batch_size * steps, seed=0)
    data = jax.device_put({"audio": raw["audio"], "video": raw["video"]})
    layouts = _layouts()
    print(
        f"bench sweep: K = {len(LEARNING_RATES)} configs, batch {batch_size}, {steps} steps an "
        f"epoch, {args.rounds} rounds, --precision {args.precision}, "
        f"{len(jax.devices())} {jax.devices()[0].platform} device(s); a CPU device holds up to "
        f"{MAX_SIDE_BY_SIDE} trials side by side"
    )
    columns = ("sequential", *layouts)
    print(f"  {'trials/h':<18}" + "".join(f"{name:>14}" for name in columns) + "   ratios")
    whole, work, reached, chosen = [], {}, {}, {}
    sizes = {k: v for k, v in SIZES.items() if args.size == "full" or k.startswith("small")}
    for label, (hidden, layers) in sizes.items():
        trials = [
            _settings(lr, hidden, layers, batch_size, args.precision) for lr in LEARNING_RATES
        ]
        built = {"sequential": _sequential(trials, data)}
        built.update({name: build(trials, data) for name, build in layouts.items()})
        times = {name: [] for name in built}
        for _ in range(args.rounds):
            for name, (one_round, _) in built.items():
                times[name].append(one_round())
        epoch = {name: statistics.median(t) for name, t in times.items()}
        rates = {name: 3600 * len(trials) / seconds for name, seconds in epoch.items()}
        print(f"  {label:<18}" + "".join(f"{rates[n]:>14.0f}" for n in columns) + _ratios(rates))
        chosen[label] = _sweeps_layout(trials)
        whole.append((label, {name: (built[name][1], epoch[name]) for name in built}))
        work[label] = len(trials) * steps * kind_from_settings("clip", trials[0]).step_flops()
        reached[label] = {name: work[label] / seconds for name, seconds in epoch.items()}
    peak = host_peak(args.precision)
    print(peak_line(args.precision, peak))
    print(
        f"  {'GFLOP/s (share)':<18}"
        + "".join(f"{name:>14}" for name in columns)
        + "   work of the 4 trials' epoch (products, from the layer shapes)"
    )
    for label, rates in reached.items():
        cells = "".join(f"{r / 1e9:>7.0f} ({r / peak['peak']:>4.0%})" for r in rates.values())
        print(f"  {label:<18}{cells}   {work[label] / 1e9:.1f} GFLOP")
    print(
        f"whole trials of {TRIAL_EPOCHS} epochs, projected as compile + {TRIAL_EPOCHS} x the "
        "median epoch (compile seconds in brackets):"
    )
    for label, parts in whole:
        hours = {name: (c + TRIAL_EPOCHS * e) / 3600 for name, (c, e) in parts.items()}
        rates = {name: len(LEARNING_RATES) / h for name, h in hours.items()}
        cells = "".join(f"{rates[n]:>8.0f} ({parts[n][0]:>4.1f})" for n in columns)
        print(f"  {label:<18}{cells}{_ratios(rates)}")
    for label, layout in chosen.items():
        print(f"the sweep command trains the {label} group {layout}")


def _ratios(rates: dict) -> str:
    """Each group layout's rate over the sequential one's."""
    groups = [name for name in rates if name != "sequential"]
    return "   " + ", ".join(f"{name} {rates[name] / rates['sequential']:.2f}x" for name in groups)
