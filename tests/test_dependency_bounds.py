"""pyproject.toml's version ranges, requirements-cpu.txt's pins and the installed packages agree.

``make lowest`` installs every dependency at its lower bound and runs the suite there; these
tests hold the files to what that check relies on, in whichever environment runs them.
"""

import importlib.metadata
import tomllib

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from tests.import_rules import ROOT

PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
DECLARED = [Requirement(text) for text in PROJECT["dependencies"]] + [
    Requirement(text) for extra in PROJECT["optional-dependencies"].values() for text in extra
]


def pins() -> dict[str, Version]:
    pinned = {}
    for line in (ROOT / "requirements-cpu.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            requirement = Requirement(line)
            (specifier,) = requirement.specifier
            assert specifier.operator == "==", line
            pinned[canonicalize_name(requirement.name)] = Version(specifier.version)
    return pinned


def lower_bound(requirement: Requirement) -> Version | None:
    bounds = [Version(s.version) for s in requirement.specifier if s.operator in (">=", "==")]
    return max(bounds) if bounds else None


@pytest.mark.parametrize("requirement", DECLARED, ids=str)
def test_each_dependency_has_a_lower_bound_its_pin_and_the_installed_version_meet(requirement):
    assert lower_bound(requirement) is not None, f"{requirement} has no lower bound"
    pinned = pins()
    name = canonicalize_name(requirement.name)
    assert name in pinned, f"{requirement.name} is declared but not pinned in requirements-cpu.txt"
    assert requirement.specifier.contains(pinned[name]), (str(requirement), str(pinned[name]))
    try:
        installed = Version(importlib.metadata.version(requirement.name))
    except importlib.metadata.PackageNotFoundError:
        return  # An extra this environment leaves out.
    # A local build label (torch's +cpu) is the same release.
    assert requirement.specifier.contains(Version(installed.public)), (str(requirement), installed)


def test_jax_comes_with_a_jaxlib_of_its_release():
    """jax and jaxlib are released together; the pins must name one release."""
    pinned = pins()
    assert pinned["jax"] == pinned["jaxlib"]
