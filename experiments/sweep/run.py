"""``steve-audio sweep SPEC.toml --out SWEEP``: a grid of training configs, each group of equal
shapes trained as one compiled program, with a results table and plots.

``SWEEP/`` holds ``sweep.json`` (the validated spec without its trials, which the axes make
again, and the data's fingerprints, for ``--resume``), ``spec.toml`` (a copy),
``trials/<id>/`` (ordinary run directories), ``results.csv`` / ``results.json`` (one row per
trial) and ``sweep.png``.
"""

import csv
import io
import math
import sys
from pathlib import Path

import jax

from experiments.sweep.kinds import kind_from_settings, load_kind_data, sweep_trial
from experiments.sweep.plot import plot_sweep
from experiments.sweep.spec import (
    TABLES,
    group_trials,
    load_spec,
    spec_record,
    with_base_setting,
)
from jaxclip.data.pairs import fingerprint
from jaxclip.errors import UserInputError
from jaxclip.fileio import (
    atomic_dir,
    check_out_dir,
    nothing,
    read_json,
    write_json_atomic,
    write_text_atomic,
)
from jaxclip.progress import progress
from jaxclip.train.run import TRAINING_SET, preflight
from jaxclip.train.rundir import RUN_FILE, divergence_of, read_metrics
from jaxclip.train.scalars import check_scalar_dir
from jaxclip.train.trials import group_devices, train_trials, trial_dir

SWEEP_FILE = "sweep.json"
PREPARE_BAR_FROM = 100  # Trials in a group from which preparing them shows a bar.
LOWER_IS_BETTER = ("val_loss", "train_loss", "val_loss_1200")
HIGHER_IS_BETTER = ("val_a2v_r10", "val_v2a_r10", "val_a2v_r1")


def _data_path(spec_path: Path, name: str) -> Path:
    path = Path(name)
    return path if path.is_absolute() else spec_path.parent / path


def prepare_sweep_dir(out: Path, identity: dict, spec_text: str, resume: bool) -> None:
    check_out_dir(out)
    if resume:
        if not (out / SWEEP_FILE).is_file():
            raise UserInputError(f"{out}: --resume needs a sweep directory ({SWEEP_FILE})")
        if _with_new_settings(read_json(out / SWEEP_FILE), identity) != identity:
            raise UserInputError(
                f"{out}: --resume with a changed spec or data; start a new --out instead"
            )
        return
    check_out_dir(out, "pass --resume or a new --out", may_hold=nothing)
    if out.is_dir():
        out.rmdir()  # Empty: the sweep's folder is made beside it and renamed into place.
    try:
        with atomic_dir(out) as made:
            write_json_atomic(made / SWEEP_FILE, identity)
            write_text_atomic(made / "spec.toml", spec_text)
    except FileExistsError:
        raise UserInputError(
            f"{out}: another sweep created this folder meanwhile; pass --resume or a new --out"
        ) from None


def _with_new_settings(stored: dict, identity: dict) -> dict:
    """A ``sweep.json`` written before a setting existed, with that setting at its default:
    the value its trials trained with. (Only a setting the kind's table declares and the
    stored base lacks is filled, so a changed value still differs.)"""
    spec, defaults = stored.get("spec", {}), TABLES.get(identity["spec"]["kind"])
    if not isinstance(spec.get("base"), dict) or defaults is None:
        return stored
    new = {k: v for k, v in defaults.default_values().items() if k not in spec["base"]}
    return {**stored, "spec": {**spec, "base": {**spec["base"], **new}}}


def run_sweep(args) -> int:
    spec_path = Path(args.spec)
    spec = load_spec(spec_path, args.max_trials)
    if args.precision:
        spec = with_base_setting(spec, "precision", args.precision)
    kind = spec["kind"]
    train = load_kind_data(kind, _data_path(spec_path, spec["train"]))
    val = load_kind_data(kind, _data_path(spec_path, spec["val"])) if spec["val"] else None
    identity = {
        "spec": spec_record(spec),
        "train_fingerprint": fingerprint(train),
        "val_fingerprint": fingerprint(val) if val is not None else None,
    }
    check_scalar_dir(args.tensorboard)
    groups = group_trials(spec)
    chunk_size = args.max_parallel or max(len(names) for names in groups)
    for names in groups:  # Every group is checked before anything is written.
        check_group(
            kind_from_settings(kind, spec["trials"][names[0]]),
            train,
            min(len(names), chunk_size),
            spec["train"],
        )
    out = Path(args.out)
    prepare_sweep_dir(out, identity, spec_path.read_text(), args.resume)
    print(
        f"sweep: {len(spec['trials']):,} trials in {len(groups)} groups of equal shapes, "
        "one compiled program each",
        file=sys.stderr,
    )
    for number, names in enumerate(groups, start=1):
        for start in range(0, len(names), chunk_size):
            chunk = names[start : start + chunk_size]
            trials = [
                sweep_trial(
                    kind,
                    name,
                    trial_dir(out, name),
                    spec["trials"][name],
                    train,
                    val,
                    identity["train_fingerprint"],
                    identity["val_fingerprint"],
                    Path(args.tensorboard) / name if args.tensorboard else None,
                )
                for name in progress(
                    chunk,
                    desc=f"sweep group {number}/{len(groups)}: preparing",
                    unit="trial",
                    file=sys.stderr,
                    leave=False,
                    disable=len(chunk) < PREPARE_BAR_FROM,
                )
            ]
            train_trials(
                trials, train, resume=args.resume, label=f"sweep group {number}/{len(groups)}"
            )
    rows = collect_results(out, spec)
    write_results(out, rows)
    print_ranked_table(rows, spec["axes"])
    plot_sweep(
        out / "sweep.png",
        rows,
        spec["axes"],
        {n: read_metrics(trial_dir(out, n)) for n in spec["trials"]},
    )
    print(f"wrote {out}: results.csv, results.json, sweep.png, trials/", file=sys.stderr)
    return 0


def check_group(kind, train: dict, trials: int, source: str = TRAINING_SET) -> None:
    """Refuses, before anything is built, a group (its first trial's ``kind``) whose
    ``trials`` trained at once cannot train or fit its devices, as a single run is refused
    (``jaxclip.train.run.preflight``): each trial trains whole on one device, and CPU devices
    share the host's memory."""
    devices = group_devices(jax.local_devices(), trials)
    on_cpu = devices[0].platform == "cpu"
    preflight(
        kind,
        train,
        devices[:1],
        copies=trials if on_cpu else math.ceil(trials / len(devices)),
        source=source,
        advice="shrink the trials' sizes, or train fewer at once with --max-parallel",
    )


def ranking_metric(rows: list[dict]) -> str:
    return (
        "best_val_loss"
        if any(r.get("best_val_loss") is not None for r in rows)
        else "best_train_loss"
    )


def collect_results(out: Path, spec: dict) -> list[dict]:
    rows = []
    for name, settings in spec["trials"].items():
        records = read_metrics(trial_dir(out, name))
        row = {"trial": name, **{axis: settings[axis] for axis in spec["axes"]}}
        row["epochs_done"] = records[-1]["epoch"] if records else 0
        row["status"] = trial_status(trial_dir(out, name), row["epochs_done"], settings["epochs"])
        for metric in LOWER_IS_BETTER + HIGHER_IS_BETTER:
            values = [r[metric] for r in records if metric in r and math.isfinite(r[metric])]
            pick = min if metric in LOWER_IS_BETTER else max
            row[f"final_{metric}"] = values[-1] if values else None
            row[f"best_{metric}"] = pick(values) if values else None
        rows.append(row)
    key = ranking_metric(rows)
    return sorted(rows, key=lambda r: (r[key] is None, r[key] if r[key] is not None else 0))


def trial_status(run_dir: Path, epochs_done: int, epochs: int) -> str:
    """``diverged`` (its run.json records where), ``finished`` or ``stopped``."""
    run_file = run_dir / RUN_FILE
    record = read_json(run_file) if run_file.is_file() else None
    if isinstance(record, dict) and divergence_of(record):
        return "diverged"
    return "finished" if epochs_done == epochs else "stopped"


def write_results(out: Path, rows: list[dict]) -> None:
    columns = [c for c in rows[0] if any(r.get(c) is not None for r in rows)]
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(out / "results.csv", buffer.getvalue())
    write_json_atomic(out / "results.json", rows)


def print_ranked_table(rows: list[dict], axes: list[str]) -> None:
    key = ranking_metric(rows)
    extras = [c for c in ("best_val_a2v_r10", "final_train_loss") if rows[0].get(c) is not None]
    columns = ["rank", "trial", *axes, key, *extras, "status"]
    table = [
        [
            str(rank),
            row["trial"],
            *(_cell(row[a]) for a in axes),
            _cell(row[key]),
            *(_cell(row[c]) for c in extras),
            row["status"],
        ]
        for rank, row in enumerate(rows, start=1)
    ]
    widths = [max(len(c), *(len(line[i]) for line in table)) for i, c in enumerate(columns)]
    print(f"\nsweep results, ranked by {key}")
    print("  " + "  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True)))
    for line in table:
        print("  " + "  ".join(c.rjust(w) for c, w in zip(line, widths, strict=True)))


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)
