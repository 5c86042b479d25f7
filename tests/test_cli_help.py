"""``--help`` says what every command and option does and shows each default; ``--version``."""

import argparse
import re
import tomllib

import pytest

from experiments.cli.dataset import build_defaults
from experiments.cli.parser import DefaultsHelpFormatter, build_parser
from tests.conftest import assert_clean_failure, write_dataset_dir
from tests.import_rules import ROOT


def subcommands() -> dict[str, argparse.ArgumentParser]:
    (action,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(action.choices)


def options(parser):
    quiet = (argparse._HelpAction, argparse._VersionAction)
    return [action for action in parser._actions if not isinstance(action, quiet)]


def shown_help(action) -> str:
    """An option's help as ``--help`` prints it, its %-placeholders filled."""
    text = DefaultsHelpFormatter("steve-audio")._get_help_string(action)
    return text % {"default": action.default, "choices": action.choices}


def test_every_command_and_option_says_what_it_does():
    commands = subcommands()
    assert len(commands) == 20
    commands |= {f"bench {name}": parser for name, parser in bench_commands().items()}
    for name, parser in commands.items():
        assert parser.description, name
        for action in options(parser):
            assert action.help and action.help.strip(), (name, action.dest)


def test_every_default_is_shown_once():
    checked = 0
    for name, parser in subcommands().items():
        for action in options(parser):
            text = shown_help(action)
            assert text.count("(default") <= 1, (name, action.dest, text)
            default = action.default
            if name == "build-dataset" and action.dest in build_defaults():
                assert default == build_defaults()[action.dest], (action.dest, default)
            if action.required or default is None or default is False or default == []:
                continue
            assert str(default) in text or "default" in text, (name, action.dest, text)
            checked += 1
    assert checked > 50


@pytest.mark.parametrize(
    ("command", "shown"),
    [
        # The paper's AV-CLIP recipe and the original prior script's (REFERENCE §1, §2).
        (
            "train-clip",
            ["(default: 100)", "(default: 1024)", "(default: 0.001)", "(default: 0.01)"],
        ),
        ("train-prior", ["(default: 500)", "(default: 2048)", "(default: 0.0001)"]),
        ("build-dataset", ["(default: 64)", "(default: auto)"]),
    ],
)
def test_help_prints_the_recipe_defaults(cli, command, shown):
    result = cli(command, "--help")
    assert result.code == 0
    text = re.sub(r"\s+", " ", result.out)
    for fragment in shown:
        assert fragment in text, fragment


def test_the_top_level_help_lists_each_command_with_its_description(cli):
    listed = cli("--help").out
    for name, parser in subcommands().items():
        assert re.search(rf"^    {re.escape(name)}\b", listed, re.M), name
        assert parser.description.split()[0] in listed


def test_version_is_the_package_version(cli):
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    result = cli("--version")
    assert result.code == 0
    assert result.out.strip() == f"steve-audio {version}"


def write_each_input_form(root, pairs) -> dict[str, object]:
    """The same pairs in every form a dataset argument's help names, keyed by how it names it."""
    import numpy as np
    import torch

    np.savez(root / "pairs.npz", **pairs)
    torch.save({key: torch.from_numpy(value) for key, value in pairs.items()}, root / "pairs.pt")
    torch.save({key: torch.from_numpy(value) for key, value in pairs.items()}, root / "p.pth")
    (root / "npy").mkdir()
    for key, value in pairs.items():
        np.save(root / "npy" / f"{key}.npy", value)
    return {
        ".npz": root / "pairs.npz",
        ".pt": root / "pairs.pt",
        ".pth": root / "p.pth",
        "DS/": write_dataset_dir(root / "DS", pairs, [(0, 3), (3, 7)]),
        ".npy": root / "npy",
    }


@pytest.mark.parametrize(
    ("command", "option"),
    [("train-clip", "--train"), ("train-clip", "--val"), ("train-prior", "--train"),
     ("eval-clip", "--data"), ("prior-data", "--data"), ("split", "--data")],
)  # fmt: skip
def test_a_dataset_option_names_every_form_the_loader_reads(tmp_path, command, option):
    import numpy as np

    from jaxclip.data.pairs import load_arrays

    rng = np.random.default_rng(0)
    pairs = {"audio": rng.normal(size=(7, 527)).astype(np.float32),
             "video": rng.normal(size=(7, 512)).astype(np.float32)}  # fmt: skip
    (action,) = [a for a in subcommands()[command]._actions if option in a.option_strings]
    for form, path in write_each_input_form(tmp_path, pairs).items():
        assert form in action.help, (command, option, form)
        loaded = load_arrays(path)
        for key, value in pairs.items():
            np.testing.assert_array_equal(loaded[key], value, err_msg=form)


BENCH_MODULES = {"clip": ("clip", "device"), "prior": ("prior",), "sweep": ("sweep",),
                 "stream": ("stream",), "checksum": ("checksum",), "dataset": ("dataset",),
                 "gpu": ("gpu",), "inspect": ("inspect",)}  # fmt: skip


def bench_commands() -> dict[str, argparse.ArgumentParser]:
    (targets,) = [
        a for a in subcommands()["bench"]._actions if isinstance(a, argparse._SubParsersAction)
    ]
    return dict(targets.choices)


def test_each_bench_takes_exactly_the_options_its_code_reads():
    """The oracle is each bench's own source: the ``args.<option>`` it reads (``--device``
    picks the clip bench's report, and is read there too)."""
    commands = bench_commands()
    assert sorted(commands) == sorted(BENCH_MODULES)
    for bench, modules in BENCH_MODULES.items():
        read = set()
        for module in modules:
            source = (ROOT / "experiments" / "bench" / f"{module}.py").read_text()
            read |= set(re.findall(r"args\.([a-z_0-9]+)", source))
        taken = {a.dest for a in options(commands[bench])}
        assert taken == read | ({"device"} if bench == "clip" else set()), bench


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (
            ["clip", "--gigabytes", "4"],
            "steve-audio bench clip: unrecognized arguments: --gigabytes 4",
        ),
        (["dataset", "--precision", "bf16"], "steve-audio bench dataset: unrecognized arguments"),
        (["prior", "--batch-size", "1024"], "steve-audio bench prior: unrecognized arguments"),
        (["stream", "--steps", "2"], "(see steve-audio bench stream --help)"),
        (["clip", "--device", "cpu", "--profile"], "bench clip --device does not use --profile"),
        (["clip", "--device", "cpu", "--precision", "bf16"], "does not use --precision"),
        (["clip", "--device", "cpu", "--torch-bf16"], "does not use --torch-bf16"),
        (["clip", "--devices", "2"], "bench clip uses --devices only with --device"),
        (["gpu"], "the following arguments are required: --out"),
    ],
)
def test_a_bench_refuses_an_option_it_would_ignore_in_one_line_and_runs_nothing(cli, argv, named):
    result = cli("bench", *argv)
    assert_clean_failure(result, named)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["clip"], {"steps": 5, "batch_size": 1024, "rounds": 3, "precision": "float32"}),
        (["prior"], {"steps": 20, "matmul_precision": "highest", "rounds": 3}),
        (["sweep", "--steps", "7"], {"steps": 7, "size": "full"}),
        (["sweep"], {"steps": 3, "batch_size": 1024}),
        (["checksum"], {"gigabytes": 4.0}),
        (["dataset"], {"seconds": 60.0, "size": "small", "decode_workers": None}),
        (["inspect"], {"rounds": 3}),
    ],
)
def test_each_bench_has_its_own_defaults_shown_in_its_help(argv, expected):
    args = build_parser().parse_args(["bench", *argv])
    for dest, value in expected.items():
        assert getattr(args, dest) == value, dest
    command = bench_commands()[argv[0]]
    shown = " ".join(command.format_help().split())
    for dest in expected:
        default = command.get_default(dest)
        if default is not None and dest not in ("precision", "matmul_precision"):
            assert f"(default: {default})" in shown, dest


def test_a_device_report_option_check_leaves_the_other_benches_alone():
    from experiments.cli.bench import check_device_report

    for argv in (["prior", "--device", "cpu", "--profile"], ["clip", "--profile"],
                 ["clip", "--device", "cpu", "--devices", "2"]):  # fmt: skip
        check_device_report(build_parser().parse_args(["bench", *argv]))
