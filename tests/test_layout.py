"""The package layout keeps its rules (LAYOUT.md), and a wheel carries the whole of it.

The rule check (tests/import_rules.py) runs on the real tree, and on copies of it with one
breach written in, so each kind of breach is shown to fail."""

import shutil
import subprocess
import sys
import zipfile

import pytest

from tests.import_rules import (
    PACKAGES,
    ROOT,
    flags_in,
    package_arrows,
    problems,
    tree_sources,
)

IGNORED = shutil.ignore_patterns("__pycache__", "*.pyc")


@pytest.fixture(scope="module")
def sources() -> dict[str, str]:
    return tree_sources()


def test_the_tree_keeps_every_import_rule(sources):
    assert problems(sources) == []


def test_the_packages_import_in_five_arrows_down_three_floors(sources):
    assert package_arrows(sources) == {
        ("prior", "jaxclip"),
        ("policy_bridge", "jaxclip"),
        ("experiments", "jaxclip"),
        ("experiments", "prior"),
        ("experiments", "policy_bridge"),
    }


def with_line(sources, module: str, line: str, lazy: bool = False) -> dict[str, str]:
    """The tree with ``line`` added to ``module``, at its top or inside a new function."""
    added = f"\n\ndef _breach():\n    {line}\n" if lazy else f"\n{line}\n"
    return {**sources, module: sources[module] + added}


BREACHES = [
    # (module, line, lazy, what the problem line says)
    ("jaxclip.train.epoch", "from jaxclip.clip.config import ClipConfig", False, "upward"),
    ("jaxclip.data.pairs", "from jaxclip.train.epoch import recipe_steps", True, "upward"),
    ("jaxclip.fileio", "import prior.loss", True, "upward"),
    ("prior.loss", "from experiments.cli.parser import build_parser", True, "upward"),
    ("jaxclip.nn.layers", "from jaxclip.errors import UserInputError", False, "only jax"),
    ("prior.model", "from policy_bridge.models import torch_prior", True, "independent"),
    ("jaxclip.data.split", "from jaxclip.parallel.devices import data_mesh", True, "independent"),
    ("jaxclip.data.arrays", "from jaxclip.data.pairs import load_arrays", True, "circle"),
    ("jaxclip.train.epoch", "from jaxclip.train.runners import make_epoch", True, "circle"),
    ("jaxclip.train.trainer", "import argparse", False, "argparse outside"),
    ("experiments.main", "import argparse", True, "argparse outside"),
    ("jaxclip.clip.training", "import torch", True, "torch outside"),
    ("experiments.bench.clip", "import torch.nn.functional as F", True, "torch outside"),
    ("prior.training", "from transformers import ASTConfig", True, "transformers outside"),
    ("jaxclip.data.arrays", "import torch", False, "not lazily"),
    (
        "prior.training",
        "from jaxclip.clip.training import clip_step",
        False,
        "shares jaxclip.train",
    ),
    ("prior.evaluate", "from jaxclip.clip.config import ClipConfig", True, "shares jaxclip.train"),
    ("experiments.sweep.spec", "from experiments.cli.arguments import seed", False, "upward"),
    ("experiments.demo.run", "from experiments.cli.demo import run_command", True, "upward"),
    ("experiments.bench.clip", "from experiments.demo.plots import Panel", True, "independent"),
    ("experiments.cli.clip", "from experiments.main import main", True, "upward"),
    ("experiments.synthetic_video", "from experiments.sweep.run import run_sweep", True, "upward"),
    ("jaxclip.train.rundir", 'HINT = "pass --resume"', False, "names the flag --resume"),
    ("prior.training", 'HINT = f"lower {x} --latent-dim"', False, "names the flag --latent-dim"),
    ("policy_bridge.export", 'HINT = "run steve-audio goal"', False, "steve-audio goal"),
]


def test_a_docstring_may_name_a_flag_and_the_cli_may_name_any():
    assert flags_in('"""Set by --lr."""\n\ndef f():\n    """--beta."""\n    return "-- x"') == []
    assert flags_in('X = ("a", f"b --batch-size {n}")') == [("--batch-size", 1)]
    cli = {"experiments.cli.clip": 'HELP = "pass --resume"'}
    assert problems(cli) == []


@pytest.mark.parametrize(("module", "line", "lazy", "said"), BREACHES)
def test_each_kind_of_breach_is_caught(sources, module, line, lazy, said):
    found = problems(with_line(sources, module, line, lazy))
    # An upward import may close a circle too; the breach itself must be named.
    assert any(said in problem and (module in problem) for problem in found), found


def test_torch_is_allowed_lazily_in_the_array_readers_and_anywhere_in_policy_bridge(sources):
    assert problems(with_line(sources, "jaxclip.data.arrays", "import torch", lazy=True)) == []
    assert problems(with_line(sources, "policy_bridge.export", "import torch")) == []


def test_a_wheel_holds_every_package_and_its_entry_point_runs_help(tmp_path):
    """Built without network (setuptools from the environment) from a copy of the tree, so the
    build leaves nothing in the checkout; ``--help`` runs from the unpacked wheel alone."""
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, source / name)
    for package in PACKAGES:
        shutil.copytree(ROOT / package, source / package, ignore=IGNORED)
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", tmp_path, source],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    (wheel,) = tmp_path.glob("steve_audio-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        archive.extractall(tmp_path / "unpacked")
    packages = {
        str(init.parent.relative_to(ROOT))
        for top in PACKAGES
        for init in (ROOT / top).rglob("__init__.py")
    }
    assert packages and all(f"{package}/__init__.py" in names for package in packages)
    (metadata,) = [name for name in names if name.endswith(".dist-info/METADATA")]
    assert "License-Expression: MIT" in (tmp_path / "unpacked" / metadata).read_text()
    assert any(name.endswith(".dist-info/licenses/LICENSE") for name in names)
    (entry_points,) = [name for name in names if name.endswith("entry_points.txt")]
    assert (
        "steve-audio = experiments.main:main" in (tmp_path / "unpacked" / entry_points).read_text()
    )
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import experiments.main as m; "
        "assert m.__file__.startswith(sys.argv[1]), m.__file__; m.main(['--help'])"
    )
    ran = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "unpacked")],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert ran.returncode == 0, ran.stderr
    assert "build-dataset" in ran.stdout and "train-clip" in ran.stdout


# Each package, and the first cell of the README's layout row that names its modules.
LAYOUT_ROWS = {
    "jaxclip/train": "| `jaxclip/train/` |",
    "policy_bridge/dataset": "| `policy_bridge/` |",
}


@pytest.mark.parametrize("package", sorted(LAYOUT_ROWS))
def test_the_readmes_layout_table_names_every_module_of_the_engine_and_the_builder(package):
    lines = (ROOT / "README.md").read_text().splitlines()
    (row,) = [line for line in lines if line.startswith(LAYOUT_ROWS[package])]
    modules = sorted(p.stem for p in (ROOT / package).glob("*.py") if p.stem != "__init__")
    assert [m for m in modules if f"`{m}`" not in row] == []
