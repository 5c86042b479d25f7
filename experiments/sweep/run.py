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

from experiments.sweep.kinds import (
    check_group,
    check_groups,
    kind_from_settings,
    load_kind_data,
    train_groups,
)
from experiments.sweep.plot import cell_text, plot_sweep
from experiments.sweep.spec import (
    TABLES,
    group_trials,
    load_spec,
    spec_record,
    trial_name,
    with_base_setting,
)
from experiments.sweep.study import (
    EMBEDDED_STORE,
    first_tries,
    is_beyond_budget,
    load_existing_study,
    open_storage,
    open_study,
    root_number,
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
from jaxclip.runlock import is_unlocked
from jaxclip.train.rundir import RUN_FILE, divergence_of, read_metrics, stop_of
from jaxclip.train.scalars import check_scalar_dir
from jaxclip.train.trials import trial_dir

SWEEP_FILE = "sweep.json"
LOWER_IS_BETTER = ("val_loss", "train_loss", "val_loss_1200")
HIGHER_IS_BETTER = ("val_a2v_r10", "val_v2a_r10", "val_a2v_r1")


def _data_path(spec_path: Path, name: str) -> Path:
    path = Path(name)
    return path if path.is_absolute() else spec_path.parent / path


def prepare_sweep_dir(
    out: Path, identity: dict, spec_text: str, resume: bool, join: bool = False
) -> None:
    """Makes ``out`` a new sweep's folder, or checks that it is this one's (``resume``; and
    with ``join``, a search's, whichever process got there first)."""
    check_out_dir(out)
    if join and (out / SWEEP_FILE).is_file():
        if _with_new_settings(read_json(out / SWEEP_FILE), identity) != identity:
            raise UserInputError(
                f"{out}: holds another sweep (its spec or data differ); start a new --out"
            )
        return
    if resume and not join:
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
        if join:  # Another process of this search made it meanwhile: join it, or refuse.
            return prepare_sweep_dir(out, identity, spec_text, resume, join)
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
    if spec.get("search"):
        return _search(args, spec, spec_path, (train, val), identity)
    groups = group_trials(spec)
    check_groups(kind, groups, spec["trials"], train, args.max_parallel, spec["train"])
    out = Path(args.out)
    prepare_sweep_dir(out, identity, spec_path.read_text(), args.resume)
    print(
        f"sweep: {len(spec['trials']):,} trials in {len(groups)} groups of equal shapes, "
        "one compiled program each",
        file=sys.stderr,
    )
    fingerprints = (identity["train_fingerprint"], identity["val_fingerprint"])
    train_groups(
        kind, groups, spec["trials"], (train, val, fingerprints), out, args, "sweep",
        resume=args.resume,
    )  # fmt: skip
    report_results(out, spec)
    return 0


def report_results(out: Path, spec: dict, study=None) -> list[dict]:
    """``results.csv``, ``results.json`` and ``sweep.png`` of the whole sweep (a search's
    ``study``: every trial asked so far), and the ranked table on stdout."""
    trials = spec["trials"] if study is None else study_trials(study, spec)
    rows = collect_results(out, spec, trials, study_statuses(study) if study else {})
    if not rows:
        print("no trial has been asked yet", file=sys.stderr)
        return rows
    write_results(out, rows)
    print_ranked_table(rows, spec["axes"])
    metrics = {n: read_metrics(trial_dir(out, n)) for n in trials}
    space = spec["search"]["space"] if spec.get("search") else None
    plot_sweep(out / "sweep.png", rows, spec["axes"], metrics, space)
    print(f"wrote {out}: results.csv, results.json, sweep.png, trials/", file=sys.stderr)
    return rows


def sweep_results(args) -> int:
    """``sweep-results SWEEP``: the ranked table of a running or finished sweep, and its
    ``results.*`` and ``sweep.png`` written again."""
    out = Path(args.sweep)
    if not (out / SWEEP_FILE).is_file() or not (out / "spec.toml").is_file():
        raise UserInputError(f"{out}: not a sweep directory (no {SWEEP_FILE} and spec.toml)")
    spec = load_spec(out / "spec.toml", max_trials=math.inf)
    study = None
    if spec.get("search"):
        if not args.storage and not (out / EMBEDDED_STORE).is_file():
            raise UserInputError(f"{out}: its study is not in it; pass the sweep's --storage")
        study = load_existing_study(
            open_storage(args.storage, out), args.study or out.resolve().name
        )
    report_results(out, spec, study)
    return 0


def _search(args, spec: dict, spec_path: Path, data, identity: dict) -> int:
    """A search (``experiments/sweep/searching.py``): its checks, its folder, its study."""
    from experiments.sweep.search import largest_settings, make_pruner, make_sampler
    from experiments.sweep.searching import run_search

    search, (train, val) = spec["search"], data
    if args.max_parallel and search["batch"] > args.max_parallel:
        raise UserInputError(
            f"{spec_path}: batch {search['batch']} is above --max-parallel {args.max_parallel}; "
            "a batch trains together, so lower batch or raise --max-parallel"
        )
    check_group(
        kind_from_settings(spec["kind"], largest_settings(spec)), train, search["batch"],
        spec["train"],
    )  # fmt: skip
    out = Path(args.out)
    name = args.study or out.resolve().name

    def study_here():
        storage = open_storage(args.storage, out, args.takeover_after)
        sampler = make_sampler(search, spec["base"]["seed"])
        pruner = make_pruner(search, spec["base"]["epochs"])
        return storage, open_study(storage, name, identity, sampler, pruner)

    if args.storage:  # Checked before anything is written; the embedded one lives in out.
        storage, study = study_here()
    prepare_sweep_dir(out, identity, spec_path.read_text(), args.resume, join=True)
    if not args.storage:
        storage, study = study_here()
    print(
        f"search: {search['trials']} trials by the {search['sampler']} sampler, {search['batch']} "
        f"at a time, pruner {search['pruner']}; study {name!r}",
        file=sys.stderr,
    )
    fingerprints = (identity["train_fingerprint"], identity["val_fingerprint"])
    run_search(study, storage, spec, (train, val, fingerprints), out, args)
    report_results(out, spec, study)
    return 0


def study_trials(study, spec: dict) -> dict:
    """Every first try of the study within its budget, by trial name: its settings."""
    latest = {}  # A retried trial's settings are its latest copy's (the same values).
    for trial in sorted(study.get_trials(deepcopy=False), key=lambda t: t.number):
        latest[root_number(trial)] = trial
    return {
        trial_name(t.number): {**spec["base"], **latest[t.number].params}
        for t in first_tries(study)
        if not is_beyond_budget(t)
    }


def study_statuses(study) -> dict:
    """What the study says of each trial not yet told from its run directory."""
    from optuna.trial import TrialState

    words = {TrialState.RUNNING: "running", TrialState.WAITING: "waiting",
             TrialState.FAIL: "failed"}  # fmt: skip
    latest = {}
    for trial in sorted(study.get_trials(deepcopy=False), key=lambda t: t.number):
        latest[trial_name(root_number(trial))] = words.get(trial.state)
    return latest


def ranking_metric(rows: list[dict]) -> str:
    return (
        "best_val_loss"
        if any(r.get("best_val_loss") is not None for r in rows)
        else "best_train_loss"
    )


def collect_results(out: Path, spec: dict, trials: dict, told: dict) -> list[dict]:
    """One row per trial (name -> settings) of ``out``; ``told``: a study's word for a trial
    its run directory does not settle (``running``, ``failed``, ``waiting``)."""
    rows = []
    for name, settings in trials.items():
        records = read_metrics(trial_dir(out, name))
        row = {"trial": name, **{axis: settings[axis] for axis in spec["axes"]}}
        row["epochs_done"] = records[-1]["epoch"] if records else 0
        row["status"] = trial_status(
            trial_dir(out, name), row["epochs_done"], settings["epochs"], told.get(name)
        )
        for metric in LOWER_IS_BETTER + HIGHER_IS_BETTER:
            values = [r[metric] for r in records if metric in r and math.isfinite(r[metric])]
            pick = min if metric in LOWER_IS_BETTER else max
            row[f"final_{metric}"] = values[-1] if values else None
            row[f"best_{metric}"] = pick(values) if values else None
        rows.append(row)
    key = ranking_metric(rows)
    return sorted(rows, key=lambda r: (r[key] is None, r[key] if r[key] is not None else 0))


def trial_status(run_dir: Path, epochs_done: int, epochs: int, told: str | None = None) -> str:
    """``done`` (all its epochs), ``pruned`` or ``diverged`` (its run.json records where);
    short of those, ``running`` while a process holds it, else the study's word (``told``)
    or ``failed``: killed or crashed, and a resume trains it on."""
    run_file = run_dir / RUN_FILE
    record = read_json(run_file) if run_file.is_file() else None
    if isinstance(record, dict) and divergence_of(record):
        return "diverged"
    if isinstance(record, dict) and stop_of(record):
        return "pruned"
    if epochs_done == epochs:
        return "done"
    if not run_dir.is_dir():
        return told or "waiting"
    if not is_unlocked(run_dir):
        return "running"
    return told if told == "running" else "failed"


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
    columns = ["rank", "trial", *axes, key, *extras, "epochs", "status"]
    table = [
        [
            str(rank),
            row["trial"],
            *(cell_text(row[a]) for a in axes),
            cell_text(row[key]),
            *(cell_text(row[c]) for c in extras),
            str(row["epochs_done"]),
            row["status"],
        ]
        for rank, row in enumerate(rows, start=1)
    ]
    widths = [max(len(c), *(len(line[i]) for line in table)) for i, c in enumerate(columns)]
    print(f"\nsweep results, ranked by {key}")
    print("  " + "  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True)))
    for line in table:
        print("  " + "  ".join(c.rjust(w) for c, w in zip(line, widths, strict=True)))
