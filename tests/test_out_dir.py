"""The one check of an output folder and the one JSON diff (``jaxclip.fileio``), and that no
module writes either again."""

import pytest

from jaxclip.errors import UserInputError
from jaxclip.fileio import check_out_dir
from tests.import_rules import ROOT

PACKAGES = ("jaxclip", "prior", "policy_bridge", "experiments")


def test_an_out_dir_may_be_missing_or_a_folder(tmp_path):
    assert check_out_dir(tmp_path / "new") == tmp_path / "new"
    assert check_out_dir(str(tmp_path)) == tmp_path
    taken = tmp_path / "file"
    taken.write_text("x")
    with pytest.raises(UserInputError) as error:
        check_out_dir(taken)
    assert str(error.value) == f"{taken}: exists and is not a directory"
    with pytest.raises(UserInputError) as error:
        check_out_dir(taken, "use a new --out", name="--tensorboard")
    assert (
        str(error.value) == f"--tensorboard {taken}: exists and is not a directory; use a new --out"
    )
    assert taken.read_text() == "x"


@pytest.mark.parametrize(
    "phrase", ["exists and is not a directory", "def first_difference(", "def _first_difference("]
)
def test_each_is_written_once(phrase):
    found = [
        str(path.relative_to(ROOT))
        for package in PACKAGES
        for path in (ROOT / package).rglob("*.py")
        if phrase in path.read_text()
    ]
    assert found == (["jaxclip/fileio.py"] if "_first" not in phrase else [])
