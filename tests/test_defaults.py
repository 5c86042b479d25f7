"""Each default lives once, in the config dataclasses: the CLI's flags and the sweep spec's
settings agree with them and with the paper's recipe, written out here by hand (REFERENCE
§1 and §2), for every setting the CLI and the sweep share."""

import pytest

from experiments.cli.parser import build_parser
from experiments.sweep.kinds import kind_from_settings
from experiments.sweep.spec import TABLES
from jaxclip.clip.config import ClipConfig
from jaxclip.train.config import TrainConfig
from prior.config import PriorConfig, PriorObjective, default_prior_train_config

# The recipe by hand: the AV-CLIP's (train_avclip.py) and the prior's (train_audio_prior.py).
PAPER = {
    "clip": {
        "lr": 1e-3, "weight_decay": 0.01, "batch_size": 1024, "hidden_dim": 1024,
        "num_layers": 10, "epochs": 100, "seed": 0, "checkpoint_every": 10,
        "recipe": "default", "precision": "float32", "clamp_logit_scale": False,
        "matmul_precision": "highest", "b1": 0.9, "b2": 0.999, "lr_multiplier": 0.01,
        "leaky_slope": 0.2, "logit_scale_init": 2.659260036932778,  # ln(1 / 0.07).
    },
    "prior": {
        "lr": 1e-4, "weight_decay": 0.01, "batch_size": 2048, "hidden_dim": 256,
        "latent_dim": 256, "beta": 1.0, "kl_reduction": "sum", "epochs": 500, "seed": 0,
        "checkpoint_every": 50, "recipe": "default", "precision": "float32",
        "matmul_precision": "highest", "b1": 0.9, "b2": 0.999,
    },
}  # fmt: skip
COMMANDS = {"clip": "train-clip", "prior": "train-prior"}


def cli_defaults(kind: str) -> dict:
    args = build_parser().parse_args([COMMANDS[kind], "--train", "t.npz", "--out", "o"])
    return vars(args)


def sweep_defaults(kind: str) -> dict:
    return TABLES[kind].default_values()


@pytest.mark.parametrize("kind", ["clip", "prior"])
def test_the_cli_and_the_sweep_default_every_shared_setting_to_the_recipe(kind):
    cli, sweep = cli_defaults(kind), sweep_defaults(kind)
    shared = sorted(cli.keys() & sweep.keys())
    assert shared == sorted(PAPER[kind])  # No shared setting goes unchecked.
    for name in shared:
        assert cli[name] == sweep[name] == PAPER[kind][name], name
        assert type(cli[name]) is type(sweep[name]) is type(PAPER[kind][name]), name


def test_the_sweeps_default_trial_is_the_config_dataclasses_own():
    """The third place: a trial of nothing but defaults builds the dataclasses' defaults."""
    clip = kind_from_settings("clip", sweep_defaults("clip"))
    assert clip.config == ClipConfig() and clip.train_config == TrainConfig()
    prior = kind_from_settings("prior", sweep_defaults("prior"))
    assert prior.config == PriorConfig() and prior.objective == PriorObjective()
    assert prior.train_config == default_prior_train_config()


def test_an_error_names_its_fields_and_the_cli_renders_them_as_flags():
    from experiments.cli.arguments import flag_of
    from jaxclip.errors import UserInputError, field

    error = UserInputError(f"{field('batch_size')} 66 is not divisible; fewer {field('devices')}")
    assert error.fields == ("batch_size", "devices")
    assert str(error) == "batch_size 66 is not divisible; fewer devices"
    assert error.render(flag_of) == "--batch-size 66 is not divisible; fewer --devices"
    plain = UserInputError("x.npz: {not a field}")  # Braces of a message stay as they are.
    assert plain.fields == () and plain.render(flag_of) == "x.npz: {not a field}"
    assert flag_of("device_data_budget") == "--device-data-budget"


def test_a_one_line_error_quotes_the_first_line_of_a_drivers_message():
    from jaxclip.errors import first_line

    assert first_line(RuntimeError("\n  connection refused\n  is the server up?\n")) == (
        "connection refused"
    )
    assert first_line(RuntimeError()) == "" and first_line(RuntimeError(" \n ")) == ""


def test_an_error_names_a_command_and_the_cli_renders_it_as_typed():
    from experiments.cli.arguments import flag_of, typed_command
    from jaxclip.errors import UserInputError, command, option

    error = UserInputError(f"DS: join it with {command('merge_dataset')} DS {option('out')} DS")
    assert error.fields == ("out",)  # A command is not a setting.
    assert str(error) == "DS: join it with merge_dataset DS out DS"
    rendered = error.render(flag_of, typed_command)
    assert rendered == "DS: join it with steve-audio merge-dataset DS --out DS"
