"""Settings as data (``jaxclip.train.settings``): one table per kind gives the command's flags,
the sweep spec's checks, the kind built from settings, ``hyper_of`` and the sweep's groups.
The oracles: literals worked out by hand, the config dataclasses, docs/reference.md."""

import argparse
import dataclasses
import json

import pytest

from experiments.cli.arguments import OneLineErrorParser
from experiments.cli.parser import build_parser
from experiments.cli.settings_flags import add_run_arguments, settings_markdown, settings_of
from experiments.sweep.run import _with_new_settings
from experiments.sweep.spec import TABLES, group_trials, load_spec
from jaxclip.clip.config import CLIP_SCHEDULE, ClipConfig
from jaxclip.clip.run import CLIP_SETTINGS, ClipRun
from jaxclip.errors import UserInputError
from jaxclip.nn.mapping import MappingConfig
from jaxclip.train.config import Schedule, TrainConfig
from jaxclip.train.settings import (
    POSITIVE,
    STATE,
    STATIC,
    TRACED,
    AnyValue,
    Choices,
    DeclaredSettings,
    Interval,
    Setting,
    SettingError,
    SettingsTable,
    config_roots,
    kind_of,
    kind_settings,
    read_path,
    replace_path,
    run_settings,
    schedule_settings,
)
from prior.training import PRIOR_SETTINGS, PriorRun
from tests.import_rules import ROOT

# The flags of train-clip and train-prior that are not settings of the kind: the data, the
# run directory, where and how the processes run, what is written beside it.
RUN_ONLY_FLAGS = {
    "train", "val", "out", "devices", "data_on", "device_data_budget", "coordinator",
    "num_processes", "process_id", "coordinator_timeout", "tensorboard", "resume",
    "drop_nonfinite",
}  # fmt: skip
COMMANDS = {"clip": "train-clip", "prior": "train-prior"}


def command_settings(command: str) -> set[str]:
    (subparsers,) = [
        a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)
    ]
    parser = subparsers.choices[command]
    dests = {a.dest for a in parser._actions if not isinstance(a, argparse._HelpAction)}
    return dests - RUN_ONLY_FLAGS


def spec_accepts(tmp_path, kind: str, name: str, value) -> bool:
    spec = tmp_path / "spec.toml"
    spec.write_text(
        f'kind = "{kind}"\ntrain = "t.npz"\n{name} = {json.dumps(value)}\n[grid]\nseed = [0, 1]\n'
    )
    try:
        load_spec(spec)
    except UserInputError as error:
        assert f"unknown key '{name}'" in str(error)
        return False
    return True


@pytest.mark.parametrize("kind", ["clip", "prior"])
def test_the_command_and_the_sweep_accept_the_same_setting_names(kind, tmp_path):
    cli = command_settings(COMMANDS[kind])
    assert cli == set(TABLES[kind].names())
    defaults = TABLES[kind].default_values()
    assert all(spec_accepts(tmp_path, kind, name, defaults[name]) for name in cli if name != "seed")
    assert not spec_accepts(tmp_path, kind, "devices", 2)  # A flag of the run, not a setting.


def test_the_clip_settings_that_a_program_takes_and_those_that_group_it():
    kind = kind_of(ClipRun, CLIP_SETTINGS, {})
    assert kind.hyper_of() == {
        "lr": 1e-3, "weight_decay": 0.01, "clamp_logit_scale": False, "lr_multiplier": 0.01,
        "leaky_slope": 0.2,
    }  # fmt: skip
    assert CLIP_SETTINGS.group_names() == ("batch_size", "hidden_dim", "num_layers", "b1", "b2")
    prior = kind_of(PriorRun, PRIOR_SETTINGS, {"beta": 0.5})
    assert prior.hyper_of() == {"lr": 1e-4, "weight_decay": 0.01, "beta": 0.5}
    assert PRIOR_SETTINGS.group_names() == (
        "batch_size", "kl_reduction", "latent_dim", "hidden_dim", "b1", "b2",
    )  # fmt: skip


def test_new_clip_flags_reach_both_towers_and_the_optimizer():
    args = build_parser().parse_args(
        ["train-clip", "--train", "t", "--out", "o", "--b1", "0.8", "--b2", "0.95"]
        + ["--lr-multiplier", "0.02", "--leaky-slope", "0.1", "--logit-scale-init", "1.5"]
        + ["--matmul-precision", "high", "--hidden-dim", "64", "--clamp-logit-scale"]
    )
    kind = kind_of(ClipRun, CLIP_SETTINGS, settings_of(args, CLIP_SETTINGS))
    tower = MappingConfig(in_dim=0, hidden_dim=64, lr_multiplier=0.02, leaky_slope=0.1)
    assert kind.config.audio == dataclasses.replace(tower, in_dim=527)
    assert kind.config.video == dataclasses.replace(tower, in_dim=512)
    assert kind.config.init_logit_scale == 1.5 and kind.config.clamp_logit_scale is True
    optim = kind.train_config.optim
    assert (optim.b1, optim.b2, optim.learning_rate) == (0.8, 0.95, 1e-3)
    assert kind.train_config.matmul_precision == "high"


def test_a_prior_sweep_varies_adams_decay_and_fixes_matmul_precision(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(
        'kind = "prior"\ntrain = "t.npz"\nmatmul_precision = "default"\n[grid]\nb2 = [0.9, 0.99]\n'
    )
    loaded = load_spec(spec)
    assert [t["b2"] for t in loaded["trials"].values()] == [0.9, 0.99]
    assert {t["matmul_precision"] for t in loaded["trials"].values()} == {"default"}
    assert group_trials(loaded) == [["t000"], ["t001"]]  # b2 is a constant of the program.
    spec.write_text('kind = "prior"\ntrain = "t.npz"\n[grid]\nmatmul_precision = ["high"]\n')
    with pytest.raises(UserInputError, match=r"matmul_precision is not sweepable \(fixed for"):
        load_spec(spec)


@pytest.mark.parametrize(
    "name, text, message",
    [
        ("b1", "1", "argument --b1: must be in [0, 1), got 1.0"),
        ("b2", "-0.5", "argument --b2: must be in [0, 1), got -0.5"),
        ("lr_multiplier", "0", "argument --lr-multiplier: must be a positive number, got 0.0"),
        ("leaky_slope", "nan", "argument --leaky-slope: must be a finite number, got nan"),
        ("logit_scale_init", "x", "argument --logit-scale-init: must be a number, got x"),
        ("epochs", "2.5", "argument --epochs: must be an integer, got 2.5"),
        ("matmul_precision", "low", "argument --matmul-precision: invalid choice: 'low'"),
    ],
)
def test_a_bad_value_of_a_new_flag_is_one_line(cli, name, text, message):
    flag = "--" + name.replace("_", "-")
    result = cli("train-clip", "--train", "t.npz", "--out", "o", flag, text)
    assert result.code == 2 and message in result.err
    assert len(result.err.strip().splitlines()) == 1


def test_the_same_check_refuses_a_spec_value_in_the_same_words(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text('kind = "clip"\ntrain = "t.npz"\n[grid]\nb1 = [0.5, 1.0]\n')
    with pytest.raises(UserInputError) as error:
        load_spec(spec)
    assert str(error.value) == f"{spec}: [grid] b1 must be in [0, 1), got 1.0"
    spec.write_text('kind = "clip"\ntrain = "t.npz"\nlr_multiplier = true\n[grid]\nseed = [0]\n')
    with pytest.raises(UserInputError) as error:
        load_spec(spec)
    assert str(error.value) == f"{spec}: lr_multiplier must be float, got True (bool)"


# A stand-in kind: one config with a momentum that no real kind has.
@dataclasses.dataclass(frozen=True)
class StandInModel:
    width: int = 8
    momentum: float = 0.9
    switch: bool = False
    label: str = "Mixed"


def stand_in_kind(table: SettingsTable):
    """A kind of run of the stand-in model, declaring ``table``."""

    @dataclasses.dataclass(frozen=True)
    class StandInKind(DeclaredSettings):
        config: StandInModel
        train_config: TrainConfig
        settings = table

    return StandInKind


def stand_in_table() -> SettingsTable:
    """The stand-in kind's table, made in the test that uses it (not at import)."""
    return SettingsTable(
        (
            *schedule_settings("rows", sweep_epochs=True),
            *run_settings(),
            Setting("width", ("config.width",), int, POSITIVE, STATIC, True, "width"),
            # The new traced setting: this one row, and the line of math that reads it.
            Setting("momentum", ("config.momentum",), float, POSITIVE, TRACED, True, "momentum"),
        ),
        config_roots(config=StandInModel(), train_config=TrainConfig(), schedule=Schedule(3, 1)),
    )


def test_a_new_traced_setting_is_one_row_in_the_cli_the_sweep_and_hyper_of(tmp_path):
    STAND_IN = stand_in_table()
    StandInKind = stand_in_kind(STAND_IN)
    parser = OneLineErrorParser(prog="stand-in")
    add_run_arguments(parser, STAND_IN)  # What train-clip and train-prior add.
    assert "--momentum MOMENTUM momentum (default: 0.9)" in build_help(parser)
    args = parser.parse_args(["--momentum", "0.5", "--width", "4"])
    kind = kind_of(StandInKind, STAND_IN, settings_of(args, STAND_IN))
    assert kind == StandInKind(StandInModel(4, 0.5), TrainConfig())
    assert kind.hyper_of() == {"lr": 1e-3, "weight_decay": 0.01, "momentum": 0.5}

    spec = tmp_path / "spec.toml"
    spec.write_text('kind = "stand_in"\ntrain = "t.npz"\n[grid]\nmomentum = [0.5, 0.7]\n')
    tables = {"stand_in": STAND_IN}
    loaded = load_spec(spec, tables=tables)
    assert [t["momentum"] for t in loaded["trials"].values()] == [0.5, 0.7]
    assert group_trials(loaded, tables) == [["t000", "t001"]]  # Traced: one program.
    spec.write_text('kind = "stand_in"\ntrain = "t.npz"\n[grid]\nmomentum = [0.5, -1]\n')
    with pytest.raises(UserInputError, match="momentum must be a positive number, got -1.0"):
        load_spec(spec, tables=tables)


def build_help(parser) -> str:
    from experiments.cli.parser import DefaultsHelpFormatter

    parser.formatter_class = DefaultsHelpFormatter
    return " ".join(parser.format_help().split())


def test_the_reference_page_shows_every_setting_as_the_tables_declare_it():
    page = (ROOT / "docs" / "reference.md").read_text()
    for table in (CLIP_SETTINGS, PRIOR_SETTINGS):
        assert settings_markdown(table) in page


def test_settings_markdown_by_hand():
    table = SettingsTable(
        (
            Setting("a_b", ("config.width",), int, Interval(1, 4), STATIC, False, "h"),
            Setting("c", ("config.momentum",), float, AnyValue(), STATE, True, "h"),
            Setting("d", ("train_config.recipe",), str, Choices(("x", "y")), TRACED, True, "h"),
            Setting("e", ("config.switch",), bool, AnyValue(), TRACED, True, "h"),
            Setting("f", ("config.label",), str, Choices(("Mixed",)), STATIC, True, "h"),
        ),
        config_roots(config=StandInModel(), train_config=TrainConfig()),
    )
    assert settings_markdown(table).splitlines()[2:] == [
        "| `--a-b` | `a_b` | `8` | in [1, 4] | fixes the program (a sweep group) | no |",
        "| `--c` | `c` | `0.9` | any float | per trial (initial state, schedule) | yes |",
        "| `--d` | `d` | `default` | x, y | a program input | yes |",
        "| `--e` | `e` | `false` | true, false | a program input | yes |",  # As TOML writes it.
        "| `--f` | `f` | `Mixed` | Mixed | fixes the program (a sweep group) | yes |",  # As is.
    ]


@pytest.mark.parametrize(
    "check, value, complaint",
    [
        (POSITIVE, 0, "must be a positive number, got 0"),
        (Interval(0, low_open=True), 1e-9, None),
        (Interval(0, 1, high_open=True), 1.0, "must be in [0, 1), got 1.0"),
        (Interval(0, 1, high_open=True), 0.0, None),
        (Interval(0, 1, high_open=True), -0.1, "must be in [0, 1), got -0.1"),
        (Interval(1, 4), 4, None),
        (Interval(1, 4), 5, "must be in [1, 4], got 5"),
        (Interval(1, 4), 0, "must be in [1, 4], got 0"),
        (Interval(1, 4, low_open=True, high_open=True), 1, "must be in (1, 4), got 1"),
        (Interval(1, 4, low_open=True, high_open=True), 4, "must be in (1, 4), got 4"),
        (Interval(1, 4, what="small", why="at most 4: why"), 5, "must be at most 4: why, got 5"),
        (Interval(1, 4, what="small", why="at most 4: why"), 0, "must be small, got 0"),
        (Interval(high=2.5), -1e30, None),
        (Interval(high=2.5), 3, "must be in (-inf, 2.5], got 3"),
        (Interval(low=-2), -3, "must be in [-2, inf), got -3"),
        (Interval(), float("inf"), "must be a finite number, got inf"),
        (Interval(), float("-inf"), "must be a finite number, got -inf"),
        (AnyValue(), float("nan"), "must be a finite number, got nan"),
        (AnyValue(), -7.0, None),
        (AnyValue(), True, None),
        (Choices(("a", "b")), "c", "must be one of a, b, got 'c'"),
        (Choices(("a", "b")), "b", None),
    ],
)  # fmt: skip
def test_checks_by_hand(check, value, complaint):
    assert check.complaint(value) == complaint


def test_a_setting_types_and_parses_its_values():
    number = Setting("x", ("config.momentum",), float, POSITIVE, TRACED, True, "h")
    count = Setting("n", ("config.width",), int, Interval(1, 9), STATIC, True, "h")
    switch = Setting("s", ("config.width",), bool, AnyValue(), TRACED, True, "h")
    name = Setting("k", ("train_config.recipe",), str, Choices(("a",)), STATIC, True, "h")
    assert number.typed(2) == 2.0 and type(number.typed(2)) is float
    assert count.typed(3) == 3 and switch.typed(False) is False and name.typed("a") == "a"
    for setting, value, words in [
        (number, True, "must be float, got True (bool)"),
        (number, "1", "must be float, got '1' (str)"),
        (count, True, "must be int, got True (bool)"),
        (count, 2.0, "must be int, got 2.0 (float)"),
        (switch, 1, "must be bool, got 1 (int)"),
        (name, 1, "must be str, got 1 (int)"),
    ]:
        with pytest.raises(SettingError) as error:
            setting.typed(value)
        assert str(error.value) == words
    assert number.parsed("0.25") == 0.25 and count.parsed("9") == 9
    for setting, text, words in [
        (number, "a", "must be a number, got a"),
        (count, "1.5", "must be an integer, got 1.5"),
        (count, "10", "must be in [1, 9], got 10"),
        (number, "-1", "must be a positive number, got -1.0"),
    ]:
        with pytest.raises(SettingError) as error:
            setting.parsed(text)
        assert str(error.value) == words
    assert number.checked(3.0) == 3.0
    with pytest.raises(SettingError, match="got 0.0"):
        number.checked(0.0)


def test_paths_read_and_replace_nested_dataclasses():
    config = ClipConfig()
    assert read_path(config, "audio.hidden_dim") == 1024
    changed = replace_path(config, "audio.hidden_dim", 32)
    assert changed.audio.hidden_dim == 32 and changed.video == config.video
    assert changed.init_logit_scale == config.init_logit_scale
    assert replace_path(config, "init_logit_scale", 1.0) == dataclasses.replace(
        config, init_logit_scale=1.0
    )
    roots = CLIP_SETTINGS.configs({"hidden_dim": 16, "epochs": 3})
    assert roots.config.audio.hidden_dim == roots.config.video.hidden_dim == 16
    assert roots.schedule == Schedule(3, CLIP_SCHEDULE.checkpoint_every)
    assert roots.train_config == TrainConfig()


def test_a_table_refuses_what_cannot_be_a_setting():
    roots = config_roots(config=StandInModel(), train_config=TrainConfig())
    assert repr(roots).startswith("Configs(config=StandInModel(width=8")
    assert [f.type for f in dataclasses.fields(roots)] == [StandInModel, TrainConfig]
    with pytest.raises(dataclasses.FrozenInstanceError):
        roots.config = None
    row = Setting("w", ("config.width",), int, POSITIVE, STATIC, True, "h")
    with pytest.raises(ValueError, match="declared twice"):
        SettingsTable((row, row), roots)
    with pytest.raises(AttributeError):
        SettingsTable((dataclasses.replace(row, paths=("config.depth",)),), roots)
    with pytest.raises(ValueError, match="w: role must be one of"):
        dataclasses.replace(row, role="sometimes")
    with pytest.raises(ValueError, match="w: a setting needs a place"):
        dataclasses.replace(row, paths=())
    table = SettingsTable((row,), roots)
    assert "w" in table and "v" not in table and table["w"] is row
    with pytest.raises(KeyError, match="'v'"):
        table["v"]
    assert table.sweepable() == ("w",) and table.names() == ("w",)


def test_a_sweep_written_before_a_setting_existed_still_resumes():
    spec = {"kind": "clip", "base": CLIP_SETTINGS.default_values(), "axes": ["lr"]}
    identity = {"spec": spec, "train_fingerprint": "f"}
    older = {"spec": {**spec, "base": {k: v for k, v in spec["base"].items() if k != "b1"}}}
    older["train_fingerprint"] = "f"
    assert _with_new_settings(older, identity) == identity
    changed = {**older, "spec": {**older["spec"], "base": {**older["spec"]["base"], "lr": 1.0}}}
    assert _with_new_settings(changed, identity) != identity
    assert _with_new_settings({"spec": {}}, identity) == {"spec": {}}


def test_the_rows_every_kind_shares_by_hand():
    """Written out from ``train-clip --help`` before the table existed: the help, the checks
    and what each row is to a program."""
    rows = [
        (s.name, s.paths, s.type, s.check.describe(), s.role, s.sweepable, s.help)
        for s in kind_settings(
            "pairs", "seeds it", config_roots(train_config=TrainConfig(), schedule=Schedule(7, 2)),
            sweep_epochs=False,
        )
    ]  # fmt: skip
    positive = f"a positive integer in [1, {2**31 - 1}]"
    assert rows == [
        ("epochs", ("schedule.epochs",), int, positive, STATE, False,
         "passes over the training set"),
        ("batch_size", ("train_config.batch_size",), int, positive, STATIC, True, "pairs per step"),
        ("lr", ("train_config.optim.learning_rate",), float, "a positive number", TRACED, True,
         "AdamW learning rate"),
        ("weight_decay", ("train_config.optim.weight_decay",), float, ">= 0", TRACED, True,
         "AdamW decoupled weight decay, on every parameter"),
        ("seed", ("train_config.seed",), int, f"an integer seed in [0, {2**63 - 1}]", STATE, True,
         "seeds it"),
        ("recipe", ("train_config.recipe",), str, "default, original", STATIC, False,
         "default: ours (see README); original: what the released training code did"),
        ("precision", ("train_config.precision",), str, "float32, bf16", STATIC, False,
         "what the training matmuls read: float32 (the recipe, default) or bf16 (bf16 "
         "operands, float32 accumulation and master weights; reaches AMX on CPU)"),
        ("matmul_precision", ("train_config.matmul_precision",), str, "highest, high, default",
         STATIC, False, "precision of the training step's float32 matmuls: highest (default, "
         "full float32 as torch), high or default (TF32-like on GPUs)"),
        ("checkpoint_every", ("schedule.checkpoint_every",), int, positive, STATE, False,
         "write checkpoints/last.npz every N epochs, and at the end"),
        ("b1", ("train_config.optim.b1",), float, "in [0, 1)", STATIC, True,
         "AdamW's first-moment decay rate (torch's betas[0])"),
        ("b2", ("train_config.optim.b2",), float, "in [0, 1)", STATIC, True,
         "AdamW's second-moment decay rate (torch's betas[1])"),
    ]  # fmt: skip
    first = Setting("x_first", ("train_config.seed",), int, POSITIVE, STATE, True, "h")
    last = dataclasses.replace(first, name="x_last")
    table = kind_settings(
        "rows", "s", config_roots(train_config=TrainConfig(), schedule=Schedule(7, 2)),
        sweep_epochs=True, model_first=(first,), model_last=(last,),
    )  # fmt: skip
    assert table.names()[:5] == ("epochs", "batch_size", "lr", "weight_decay", "x_first")
    assert table.names()[5:7] == ("seed", "recipe") and table.names()[-3:] == ("x_last", "b1", "b2")
    assert table["epochs"].sweepable and table["batch_size"].help == "rows per step"
    assert table.default_values()["epochs"] == 7 and table.default_values()["checkpoint_every"] == 2
    seed = table["seed"].check
    assert seed.complaint(0) is None and seed.complaint(2**63 - 1) is None
    assert seed.complaint(-1) == f"must be an integer seed in [0, {2**63 - 1}], got -1"
    assert seed.complaint(2**63) == f"must be an integer seed in [0, {2**63 - 1}], got {2**63}"


@pytest.mark.parametrize("command", ["train-clip", "train-prior"])
def test_the_training_commands_help_is_the_one_written_down(command, monkeypatch):
    """Every flag, its help and its default, in order: the help before the settings table
    existed, with the table's new flags (b1, b2, ...) after the old ones."""
    monkeypatch.setenv("COLUMNS", "80")  # argparse wraps to the terminal's width.
    (subparsers,) = [
        a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)
    ]
    expected = (ROOT / "tests" / "fixtures" / "help" / f"{command}.txt").read_text()
    assert subparsers.choices[command].format_help() == expected


def test_a_bool_setting_is_a_switch_that_keeps_its_default():
    from experiments.cli.settings_flags import add_setting_flag

    parser = argparse.ArgumentParser()
    off = Setting("quiet", ("config.width",), bool, AnyValue(), TRACED, True, "h")
    add_setting_flag(parser, off, False)
    add_setting_flag(parser, dataclasses.replace(off, name="loud"), True)
    assert vars(parser.parse_args([])) == {"quiet": False, "loud": True}
    assert vars(parser.parse_args(["--quiet", "--no-loud"])) == {"quiet": True, "loud": False}
    with pytest.raises(SystemExit):
        parser.parse_args(["--no-quiet"])  # A switch that is off by default has no --no-.
    args = build_parser().parse_args(["train-clip", "--train", "t", "--out", "o"])
    assert (args.resume, args.drop_nonfinite, args.clamp_logit_scale) == (False, False, False)
    args = build_parser().parse_args(["train-clip", "--train", "t", "--out", "o", "--resume"])
    assert args.resume is True
