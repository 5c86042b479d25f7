"""A search's loop, one per process: ask a batch of trials of the study (or take over a dead
process's), group them by shape, train each group as one compiled program with the pruner
judging every lane between epochs, and tell each trial's result, so that the sampler's next
batch learns from it.

A trial's run directory is ``SWEEP/trials/tNNN`` (its first try's number): an ordinary run
directory, which a taken-over trial trains on from its last checkpoint.
"""

import datetime
import sys
import time
import warnings
from pathlib import Path

from experiments.sweep.kinds import check_groups, train_groups
from experiments.sweep.search import space_of
from experiments.sweep.spec import group_trials, trial_name
from experiments.sweep.study import (
    BEYOND_BUDGET,
    Claims,
    Heartbeat,
    fail_stale_trials,
    first_tries,
    held_elsewhere,
    is_first_try,
    orphans,
    root_number,
)
from jaxclip.fileio import read_json
from jaxclip.train.rundir import RUN_FILE, divergence_of, read_metrics, stop_of
from jaxclip.train.trials import trial_dir

POLL_SECONDS = 5  # How often a process with nothing to ask looks at the others' trials.


def study_metric(spec: dict) -> str:
    """What the study minimises, reported after every epoch: the validation loss, or the
    training loss of a search without a validation set."""
    return "val_loss" if spec["val"] else "train_loss"


def trial_settings(spec: dict, trial) -> dict:
    """A trial's settings: the spec's base with the trial's draw of each searched setting
    (a taken-over or retried trial gets its stored values back)."""
    drawn = {name: _draw(trial, name, dist) for name, dist in space_of(spec["search"]).items()}
    return {**spec["base"], **drawn}


def _draw(trial, name: str, distribution):
    from optuna.distributions import CategoricalDistribution, IntDistribution

    if isinstance(distribution, CategoricalDistribution):
        return trial.suggest_categorical(name, distribution.choices)
    if isinstance(distribution, IntDistribution):
        return trial.suggest_int(name, distribution.low, distribution.high)
    return trial.suggest_float(name, distribution.low, distribution.high, log=distribution.log)


def ask_batch(study, spec: dict, claims: Claims, heartbeat: Heartbeat, takeover: int, now=None):
    """Up to ``batch`` trials for this process: taken-over ones first, then new asks; none
    once the budget's first tries are all asked (a trial asked past it is told failed)."""
    import optuna

    now = now or (lambda: datetime.datetime.now())
    budget, size = spec["search"]["trials"], spec["search"]["batch"]
    fail_stale_trials(study)
    taken = orphans(study, claims, now, takeover)
    batch = [optuna.trial.Trial(study, t._trial_id) for t in taken]
    for extra in batch[size:]:
        claims.release(root_number(extra))
    batch = batch[:size]
    # Counted before each ask, so a lone process asks none beyond the budget; processes asking
    # at once may, and the check after the ask tells those failed.
    while len(batch) < size and (len(first_tries(study)) < budget or _waiting(study)):
        with warnings.catch_warnings():
            # Optuna's heartbeat thread lives in Study.optimize; ``Heartbeat`` is this loop's.
            warnings.filterwarnings("ignore", "Heartbeat of storage", UserWarning)
            trial = study.ask()
        if is_first_try(trial) and _first_tries_before(study, trial.number) >= budget:
            trial.set_user_attr(BEYOND_BUDGET, True)
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
            break
        claims.take(root_number(trial))
        heartbeat.hold(trial)
        batch.append(trial)
    return batch


def _waiting(study) -> bool:
    """Whether a failed trial's copy waits to be asked (a database's heartbeat made it)."""
    from optuna.trial import TrialState

    return bool(study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))


def _first_tries_before(study, number: int) -> int:
    return sum(1 for t in first_tries(study) if t.number < number)


def pruning_judge(by_name: dict, metric: str, pruner: str):
    """The host loop's judge for ``by_name``'s trials: it reports each lane's ``metric`` to its
    trial after every epoch and says why the study's pruner stops it, or None. The loop asks
    after good epochs only (a loss that is not finite diverges the lane first), so each value
    is a number."""

    def judge(name: str, epoch: int, line: dict) -> str | None:
        trial, value = by_name[name], line[metric]
        trial.report(value, epoch)
        if trial.should_prune():
            return f"pruned by {pruner} after epoch {epoch} ({metric} {value:.4g})"
        return None

    return judge


def train_batch(study, spec: dict, batch: list, data, out: Path, args, label: str) -> None:
    """Trains ``batch`` (Optuna trials), each group of equal shapes as one program, and
    tells each trial's result."""

    by_name = {trial_name(root_number(t)): t for t in batch}
    settings = {name: trial_settings(spec, t) for name, t in by_name.items()}
    metric = study_metric(spec)
    judge = pruning_judge(by_name, metric, spec["search"]["pruner"])
    groups = group_trials(spec, trials=settings)
    check_groups(spec["kind"], groups, settings, data[0], args.max_parallel, spec["train"])
    train_groups(spec["kind"], groups, settings, data, out, args, label, resume=True, judge=judge)
    for name, trial in by_name.items():
        tell(study, trial, trial_dir(out, name), metric)


def tell(study, trial, run_dir: Path, metric: str) -> str:
    """Tells ``trial``'s result as its run directory records it; returns its status.
    ``metrics.jsonl`` holds good epochs only, whose losses are all numbers."""
    import optuna

    TrialState = optuna.trial.TrialState
    records = read_metrics(run_dir)
    (stored,) = [t for t in study.get_trials(deepcopy=False) if t.number == trial.number]
    reported = stored.intermediate_values
    for record in records:
        if record["epoch"] not in reported:
            trial.report(record[metric], record["epoch"])
    run = read_json(run_dir / RUN_FILE)
    if divergence_of(run):
        trial.set_user_attr("status", "diverged")
        study.tell(trial, state=TrialState.FAIL)
        return "diverged"
    if stop_of(run):
        trial.set_user_attr("status", "pruned")
        study.tell(trial, state=TrialState.PRUNED)
        return "pruned"
    trial.set_user_attr("status", "done")
    study.tell(trial, min(r[metric] for r in records))
    return "done"


def run_search(study, storage, spec: dict, data, out: Path, args) -> int:
    """This process's part of the search: batches until the budget is asked, then, while
    other processes hold trials, a wait to take over any whose process dies; returns how many
    batches it trained."""
    claims, batches, said = Claims(out), 0, None
    with Heartbeat(storage) as heartbeat:
        while True:
            batch = ask_batch(study, spec, claims, heartbeat, args.takeover_after)
            if not batch:
                elsewhere = held_elsewhere(study, claims)
                if not elsewhere:
                    break
                if said != elsewhere:
                    print(f"search: waiting on {elsewhere} trials that other processes hold "
                          "(one whose process dies is taken over)", file=sys.stderr)  # fmt: skip
                    said = elsewhere
                time.sleep(min(POLL_SECONDS, args.takeover_after))
                continue
            batches += 1
            label = f"search batch {batches}"
            names = ", ".join(trial_name(root_number(t)) for t in batch)
            print(f"{label}: {names}", file=sys.stderr)
            train_batch(study, spec, batch, data, out, args, label)
            for trial in batch:
                heartbeat.drop(trial)
                claims.release(root_number(trial))
    return batches
