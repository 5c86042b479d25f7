"""Every sweepable setting really reaches its trial: a sweep whose trials each change one
setting from a shared base, every trial bitwise equal to the same config trained alone, and
every trial different from the base. A setting that were not traced per trial (every trial
getting trial 0's value) or an axis that were ignored would fail here. The settings that
change array shapes (batch size, widths, depths) are left out: trials differing in them
cannot share a program; tests/test_sweep.py checks that they, b1, b2 and kl_reduction make
groups of their own."""

import json
import math

import numpy as np

from experiments.sweep.kinds import kind_from_settings
from experiments.sweep.spec import TABLES
from jaxclip.clip.run import train_clip_run
from prior.training import train_prior_run
from tests.test_sweep import assert_bitwise_run, params_of

CLIP_BASE = {
    "epochs": 2,
    "batch_size": 64,
    "hidden_dim": 32,
    "num_layers": 3,
    "logit_scale_init": 5.0,  # Above ln(100), so that clamp_logit_scale changes the run.
}
CLIP_CHANGED = {
    "lr": 3e-3,
    "weight_decay": 0.3,
    "b1": 0.8,
    "b2": 0.99,
    "logit_scale_init": 2.0,
    "clamp_logit_scale": True,
    "lr_multiplier": 0.02,
    "leaky_slope": 0.1,
    "seed": 1,
    "epochs": 3,
}
PRIOR_BASE = {"epochs": 2, "batch_size": 64, "hidden_dim": 32, "latent_dim": 8}
PRIOR_CHANGED = {
    "beta": 0.5,
    "kl_reduction": "mean",
    "lr": 1e-3,
    "weight_decay": 0.3,
    "seed": 1,
}


TOGETHER = ("lr", "weight_decay", "seed")


def toml_value(value) -> str:
    return json.dumps(value) if not isinstance(value, bool) else str(value).lower()


def one_at_a_time_spec(kind: str, train, base: dict, changed: dict) -> str:
    """A spec whose trial 0 is ``base``, whose trial i changes the i-th setting alone, and
    whose last trial changes lr, weight decay and seed together: one [zip] axis per setting,
    its base value everywhere but at its own trials."""
    defaults = TABLES[kind].default_values()
    lines = [f'kind = "{kind}"', f'train = "{train}"']
    # A setting that is an axis takes its base value from its column, not a base line.
    lines += [
        f"{name} = {toml_value(value)}" for name, value in base.items() if name not in changed
    ]
    lines.append("[zip]")
    last = len(changed) + 1
    for index, (name, value) in enumerate(changed.items(), start=1):
        start = base.get(name, defaults[name])
        together = name in TOGETHER
        column = [value if trial == index or (together and trial == last) else start
                  for trial in range(last + 1)]  # fmt: skip
        lines.append(f"{name} = [{', '.join(toml_value(v) for v in column)}]")
    return "\n".join(lines) + "\n"


def run_one_at_a_time(cli, tmp_path, kind, train, base, changed):
    from experiments.sweep.spec import load_spec

    spec = tmp_path / "spec.toml"
    spec.write_text(one_at_a_time_spec(kind, train, base, changed))
    out = tmp_path / "sweep"
    # Chunks of at most 6 trials keep every group side by side (on one device, as here).
    result = cli("sweep", spec, "--out", out, "--max-parallel", "6")
    assert result.code == 0, result.err
    trials = load_spec(spec)["trials"]
    assert len(trials) == len(changed) + 2
    return out, trials


def assert_every_setting_reaches_its_trial(out, trials, changed, train_alone):
    base = params_of(out / "trials" / "t000")
    for index, (name, settings) in enumerate(trials.items()):
        alone = train_alone(name, settings)
        trial = out / "trials" / name
        assert_bitwise_run(trial, alone)
        ours, theirs = (json.loads((d / "run.json").read_text()) for d in (trial, alone))
        assert ours == theirs  # The same record: configs, data fingerprint, epochs, finished.
        if index:
            setting = ([*changed, "lr, weight_decay and seed"])[index - 1]
            mine = params_of(trial)
            differs = mine.keys() != base.keys() or any(
                mine[k].shape != base[k].shape or not np.array_equal(mine[k], base[k])
                for k in base
                if k.startswith("['params']")
            )
            assert differs, f"{name} ({setting}) trained exactly the base trial"


def test_every_clip_setting_reaches_its_trial(cli, tmp_path):
    from jaxclip.data.pairs import load_pairs
    from jaxclip.data.synth import synthesize
    from jaxclip.fileio import save_npz_atomic

    train_path = tmp_path / "train.npz"
    save_npz_atomic(train_path, synthesize(300, seed=1))
    out, trials = run_one_at_a_time(cli, tmp_path, "clip", train_path, CLIP_BASE, CLIP_CHANGED)
    train = load_pairs(train_path, audio_dim=527)

    def train_alone(name, settings):
        kind = kind_from_settings("clip", settings)
        config, train_config = kind.config, kind.train_config
        alone = tmp_path / "alone" / name
        train_clip_run(
            alone, config, train_config, train, None, epochs=settings["epochs"],
            checkpoint_every=settings["checkpoint_every"], resume=False,
        )  # fmt: skip
        return alone

    assert_every_setting_reaches_its_trial(out, trials, CLIP_CHANGED, train_alone)
    assert trials["t006"]["clamp_logit_scale"] and CLIP_BASE["logit_scale_init"] > math.log(100)


def test_every_prior_setting_reaches_its_trial(cli, pipeline, tmp_path):
    from prior.data import load_prior_pairs

    out, trials = run_one_at_a_time(
        cli, tmp_path, "prior", pipeline["train"], PRIOR_BASE, PRIOR_CHANGED
    )
    train = load_prior_pairs(pipeline["train"], False)

    def train_alone(name, settings):
        kind = kind_from_settings("prior", settings)
        config, objective, train_config = kind.config, kind.objective, kind.train_config
        alone = tmp_path / "alone" / name
        train_prior_run(
            alone, config, objective, train_config, train, None, epochs=settings["epochs"],
            checkpoint_every=settings["checkpoint_every"], resume=False,
        )  # fmt: skip
        return alone

    assert_every_setting_reaches_its_trial(out, trials, PRIOR_CHANGED, train_alone)
    assert all((out / "trials" / name / "checkpoints" / "best.npz").is_file() for name in trials)
