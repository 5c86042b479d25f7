"""A search spec (``[search]`` and its four keys): what it reads, and every bad one refused in
one line that names the file, the setting and the rule, checked against the settings table."""

import optuna
import pytest

from experiments.sweep.search import DEFAULT_BATCH, largest_settings, space_of
from experiments.sweep.spec import load_spec
from jaxclip.errors import UserInputError

HEAD = 'kind = "clip"\ntrain = "train.npz"\nval = "val.npz"\n'


def spec_of(tmp_path, text: str, head: str = HEAD) -> dict:
    path = tmp_path / "spec.toml"
    path.write_text(head + text)
    return load_spec(path)


def refusal(tmp_path, text: str, head: str = HEAD) -> str:
    with pytest.raises(UserInputError) as refused:
        spec_of(tmp_path, text, head)
    message = str(refused.value)
    assert message.startswith(f"{tmp_path / 'spec.toml'}: ") and "\n" not in message
    return message.removeprefix(f"{tmp_path / 'spec.toml'}: ")


def test_the_issues_spec_reads_as_written(tmp_path):
    spec = spec_of(
        tmp_path,
        'epochs = 9\nsampler = "random"\ntrials = 27\nbatch = 9\nseed = 0\npruner = "halving"\n'
        "[search]\n"
        "lr = { log_uniform = [1e-5, 1e-2] }\n"
        "weight_decay = { uniform = [0.0, 0.1] }\n"
        "hidden_dim = { choice = [512, 1024] }\n"
        "num_layers = { int = [4, 10] }\n",
    )
    assert spec["search"] == {
        "sampler": "random",
        "trials": 27,
        "batch": 9,
        "pruner": "halving",
        "space": {
            "lr": {"log_uniform": [1e-5, 1e-2]},
            "weight_decay": {"uniform": [0.0, 0.1]},
            "hidden_dim": {"choice": [512, 1024]},
            "num_layers": {"int": [4, 10]},
        },
    }
    assert spec["axes"] == ["lr", "weight_decay", "hidden_dim", "num_layers"]
    assert spec["base"]["epochs"] == 9 and spec["base"]["seed"] == 0 and spec["trials"] == {}
    assert space_of(spec["search"]) == {
        "lr": optuna.distributions.FloatDistribution(1e-5, 1e-2, log=True),
        "weight_decay": optuna.distributions.FloatDistribution(0.0, 0.1),
        "hidden_dim": optuna.distributions.CategoricalDistribution([512, 1024]),
        "num_layers": optuna.distributions.IntDistribution(4, 10),
    }
    largest = largest_settings(spec)
    assert (largest["hidden_dim"], largest["num_layers"], largest["lr"]) == (1024, 10, 1e-2)


def test_defaults_a_random_sampler_no_pruner_and_a_batch_within_the_budget(tmp_path):
    spec = spec_of(tmp_path, "trials = 3\n[search]\nlr = { uniform = [1e-4, 1e-3] }\n")
    assert spec["search"]["sampler"] == "random" and spec["search"]["pruner"] == "none"
    assert spec["search"]["batch"] == 3 < DEFAULT_BATCH
    spec = spec_of(tmp_path, "trials = 30\n[search]\nlr = { uniform = [1e-4, 1e-3] }\n")
    assert spec["search"]["batch"] == DEFAULT_BATCH


def test_a_grid_spec_may_name_its_sampler_and_reads_as_before(tmp_path):
    plain = spec_of(tmp_path, "[grid]\nlr = [1e-3, 3e-3]\n")
    named = spec_of(tmp_path, 'sampler = "grid"\n[grid]\nlr = [1e-3, 3e-3]\n')
    assert named == plain and "search" not in plain and len(plain["trials"]) == 2


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "trials = 4\n[search]\nlr = { uniform = [-1.0, 0.1] }\n",
            "[search] lr: lr must be a positive number, got -1.0",
        ),
        (
            "trials = 4\n[search]\nb1 = { uniform = [0.5, 1.0] }\n",
            "[search] b1: b1 must be in [0, 1), got 1.0",
        ),
        (
            "trials = 4\n[search]\nnum_layers = { uniform = [2.0, 4.0] }\n",
            "[search] num_layers: uniform draws float, but num_layers is a int setting",
        ),
        (
            "trials = 4\n[search]\nlr = { int = [1, 3] }\n",
            "[search] lr: int draws int, but lr is a float setting",
        ),
        (
            "trials = 4\n[search]\nhidden_dim = { int = [0, 8] }\n",
            "[search] hidden_dim: hidden_dim must be a positive integer in [1, 2147483647], got 0",
        ),
        (
            "trials = 4\n[search]\nlr = { log_uniform = [0.0, 0.1] }\n",
            "[search] lr: lr must be a positive number, got 0.0",
        ),
        (
            "trials = 4\n[search]\nweight_decay = { log_uniform = [0.0, 0.1] }\n",
            "[search] weight_decay: log_uniform needs a positive low end, got 0.0",
        ),
        (
            "trials = 4\n[search]\nlr = { uniform = [0.1, 0.01] }\n",
            "[search] lr: uniform needs low < high, got [0.1, 0.01]",
        ),
        (
            "trials = 4\n[search]\nlr = { uniform = [0.1] }\n",
            "[search] lr: uniform takes [low, high], got [0.1]",
        ),
        (
            'trials = 4\n[search]\nprecision = { choice = ["float32", "bfloat16"] }\n',
            "[search] precision cannot be searched (fixed for a whole sweep)",
        ),
        (
            "trials = 4\n[search]\nhidden_dim = { choice = [32, 32] }\n",
            "[search] hidden_dim: choice repeats a value",
        ),
        (
            "trials = 4\n[search]\nlr = { normal = [0.0, 1.0] }\n",
            "[search] lr must be one of { uniform = [low, high] }, { log_uniform = [low, high] }, "
            "{ int = [low, high] }, { choice = the values }",
        ),
        (
            "trials = 4\n[search]\nwidth = { choice = [32, 64] }\n",
            "[search] width cannot be searched (not a setting of this kind)",
        ),
        (
            "trials = 4\nlr = 1e-3\n[search]\nlr = { uniform = [1e-4, 1e-2] }\n",
            "lr is both a base setting (lr = 0.001) and searched in [search]; keep one",
        ),
        ("[search]\nlr = { uniform = [1e-4, 1e-2] }\n", "a search needs its budget: trials = N"),
        (
            "trials = 0\n[search]\nlr = { uniform = [1e-4, 1e-2] }\n",
            "trials must be a positive integer, got 0",
        ),
        (
            "trials = 4\nbatch = 5\n[search]\nlr = { uniform = [1e-4, 1e-2] }\n",
            "batch 5 is above the budget of 4 trials",
        ),
        (
            'trials = 4\nsampler = "cmaes"\n[search]\nlr = { uniform = [1e-4, 1e-2] }\n',
            "sampler must be one of random, tpe, grid, got 'cmaes'",
        ),
        (
            'trials = 4\npruner = "asha"\n[search]\nlr = { uniform = [1e-4, 1e-2] }\n',
            "pruner must be one of halving, hyperband, median, none, got 'asha'",
        ),
        (
            'sampler = "grid"\ntrials = 4\n[search]\nlr = { uniform = [1e-4, 1e-2] }\n',
            "sampler 'grid' lists its points in [grid], not [search]",
        ),
        (
            'sampler = "tpe"\n[grid]\nlr = [1e-3]\n',
            "sampler 'tpe' needs a [search] table of distributions",
        ),
        (
            "trials = 4\n[grid]\nlr = [1e-3]\n",
            "trials belongs to a search ([search] with sampler random or tpe); a grid trains "
            "every point of its axes",
        ),
        (
            "trials = 4\n[search]\nlr = { uniform = [1e-4, 1e-2] }\n[grid]\nseed = [0, 1]\n",
            "a spec searches ([search]) or lists [grid], not both",
        ),
        ("trials = 4\n[search]\n", "[search] must name at least one setting's distribution"),
    ],
)
def test_a_bad_search_is_one_line(tmp_path, text, message):
    assert refusal(tmp_path, text) == message


def test_a_pruner_without_a_validation_set_is_refused(tmp_path):
    head = 'kind = "clip"\ntrain = "train.npz"\n'
    text = 'trials = 4\npruner = "median"\n[search]\nlr = { uniform = [1e-4, 1e-2] }\n'
    assert refusal(tmp_path, text, head) == (
        "pruner 'median' compares validation losses; give a 'val' data file"
    )


def test_a_choice_of_words_is_checked_against_the_settings_choices(tmp_path):
    head = 'kind = "prior"\ntrain = "train.npz"\ntrials = 2\n'
    bad = '[search]\nkl_reduction = { choice = ["sum", "max"] }\n'
    assert refusal(tmp_path, bad, head) == (
        "[search] kl_reduction: kl_reduction must be one of sum, mean, got 'max'"
    )
    good = spec_of(tmp_path, '[search]\nkl_reduction = { choice = ["sum", "mean"] }\n', head)
    assert good["search"]["space"] == {"kl_reduction": {"choice": ["sum", "mean"]}}
    uniform = "[search]\nkl_reduction = { uniform = [0.0, 1.0] }\n"
    assert refusal(tmp_path, uniform, head) == (
        "[search] kl_reduction: uniform draws float, but kl_reduction is a str setting"
    )


def test_each_pruner_is_optunas_counting_epochs_from_one():
    from experiments.sweep.search import make_pruner, make_sampler

    def pruner(name):
        return make_pruner({"pruner": name}, epochs=9)

    halving = pruner("halving")
    assert isinstance(halving, optuna.pruners.SuccessiveHalvingPruner)
    assert halving._min_resource == 1
    hyperband = pruner("hyperband")
    assert isinstance(hyperband, optuna.pruners.HyperbandPruner)
    assert (hyperband._min_resource, hyperband._max_resource) == (1, 9)
    assert isinstance(pruner("median"), optuna.pruners.MedianPruner)
    assert isinstance(pruner("none"), optuna.pruners.NopPruner)
    tpe = make_sampler({"sampler": "tpe"}, seed=4)
    assert isinstance(tpe, optuna.samplers.TPESampler) and tpe._constant_liar
    assert isinstance(make_sampler({"sampler": "random"}, seed=4), optuna.samplers.RandomSampler)


def test_the_largest_trial_takes_each_searched_numbers_top(tmp_path):
    spec = spec_of(
        tmp_path,
        "trials = 2\n[search]\nhidden_dim = { choice = [64, 16, 32] }\n"
        "num_layers = { int = [2, 5] }\nclamp_logit_scale = { choice = [false, true] }\n",
    )
    largest = largest_settings(spec)
    assert (largest["hidden_dim"], largest["num_layers"]) == (64, 5)
    assert largest["clamp_logit_scale"] is False  # Not a size: its first choice.


GRID = (
    "belongs to a search ([search] with sampler random or tpe); a grid trains every point of "
    "its axes"
)
MORE_BAD = {
    "trials = 4\n[search]\nlr = 0.5\n": "[search] lr must be one of { uniform = [low, high] }, "
    "{ log_uniform = [low, high] }, { int = [low, high] }, { choice = the values }",
    "trials = 4\n[search]\nlr = { uniform = 0.1 }\n": (
        "[search] lr: uniform takes [low, high], got 0.1"
    ),
    "trials = 4\n[search]\nlr = { uniform = [0.1, 0.1] }\n": (
        "[search] lr: uniform needs low < high, got [0.1, 0.1]"
    ),
    "trials = true\n[search]\nlr = { uniform = [0.1, 0.2] }\n": (
        "trials must be a positive integer, got True"
    ),
    "trials = 4\nbatch = 0\n[search]\nlr = { uniform = [0.1, 0.2] }\n": (
        "batch must be a positive integer, got 0"
    ),
    "batch = 4\n[grid]\nlr = [1e-3]\n": f"batch {GRID}",
    'pruner = "median"\n[grid]\nlr = [1e-3]\n': f"pruner {GRID}",
    "trials = 4\n[search]\nlr = { uniform = [1e-4, 1e-2] }\n[zip]\nseed = [0, 1]\n": (
        "a spec searches ([search]) or lists [zip], not both"
    ),
}


@pytest.mark.parametrize(("text", "message"), MORE_BAD.items())
def test_more_bad_searches_are_one_line(tmp_path, text, message):
    assert refusal(tmp_path, text) == message


def test_a_budget_of_one_and_a_batch_of_the_whole_budget_are_fine(tmp_path):
    one = spec_of(tmp_path, "trials = 1\n[search]\nlr = { uniform = [1e-4, 1e-3] }\n")
    assert (one["search"]["trials"], one["search"]["batch"]) == (1, 1)
    whole = spec_of(tmp_path, "trials = 5\nbatch = 5\n[search]\nlr = { uniform = [1e-4, 1e-3] }\n")
    assert whole["search"]["batch"] == 5


def test_hyperband_runs_up_to_the_epochs_even_of_a_one_epoch_search():
    from experiments.sweep.search import make_pruner

    assert make_pruner({"pruner": "hyperband"}, epochs=1)._max_resource == 1


@pytest.mark.parametrize("sampler", ["random", "tpe"])
def test_the_spec_seed_seeds_the_sampler(sampler):
    from experiments.sweep.search import make_sampler

    def first_draws(seed):
        study = optuna.create_study(sampler=make_sampler({"sampler": sampler}, seed=seed))
        return [study.ask().suggest_float("x", 0.0, 1.0) for _ in range(3)]

    assert first_draws(4) == first_draws(4) != first_draws(5)
