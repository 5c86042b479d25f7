"""The one check of an output folder, the one atomic folder and the one JSON diff
(``jaxclip.fileio``), and that no module writes them again."""

import os

import pytest

from jaxclip.errors import UserInputError
from jaxclip.fileio import atomic_dir, check_out_dir, nothing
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


def test_a_folder_that_is_not_empty_must_hold_what_it_may(tmp_path):
    assert check_out_dir(tmp_path, may_hold=nothing) == tmp_path  # Empty.
    (tmp_path / "old").write_text("x")
    with pytest.raises(UserInputError) as error:
        check_out_dir(tmp_path, "pass --resume", name="--out", may_hold=nothing)
    assert str(error.value) == f"--out {tmp_path}: already exists and is not empty; pass --resume"
    seen = []
    assert check_out_dir(tmp_path, may_hold=lambda folder: seen.append(folder) or True)
    assert seen == [tmp_path]
    assert check_out_dir(tmp_path) == tmp_path  # Without may_hold, anything.


def test_an_atomic_folder_appears_whole_or_not_at_all(tmp_path):
    target = tmp_path / "deep" / "made"
    with atomic_dir(target) as work:
        assert work.parent == target.parent and work.name.startswith(".made.new-")
        (work / "a").write_text("1")
        assert not target.exists()
    assert [p.name for p in target.iterdir()] == ["a"]
    assert oct(target.stat().st_mode & 0o777) == oct(0o777 & ~_umask())
    with pytest.raises(RuntimeError), atomic_dir(tmp_path / "failed") as work:
        (work / "a").write_text("1")
        raise RuntimeError("stop")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deep"]  # Nothing left behind.


def test_an_atomic_folder_replaces_an_old_one_only_when_asked(tmp_path):
    target = tmp_path / "report"
    target.mkdir()
    (target / "old").write_text("x")
    with pytest.raises(FileExistsError) as error, atomic_dir(target) as work:
        (work / "new").write_text("y")
    assert error.value.filename == str(target)
    assert [p.name for p in target.iterdir()] == ["old"]
    with atomic_dir(target, replace=True) as work:
        (work / "new").write_text("y")
    assert [p.name for p in target.iterdir()] == ["new"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]  # The old one is gone.


def test_an_atomic_folders_error_names_the_folder_asked_for(tmp_path):
    with pytest.raises(OSError) as error, atomic_dir(tmp_path / "made") as work:
        raise OSError(28, "No space left on device", str(work / "file"))
    assert error.value.filename == str(tmp_path / "made" / "file")
    with pytest.raises(OSError) as error, atomic_dir(tmp_path / "made"):
        raise OSError(28, "No space left on device")
    assert (error.value.errno, error.value.filename) == (28, str(tmp_path / "made"))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@pytest.mark.parametrize(
    "phrase",
    [
        "exists and is not a directory",
        "already exists and is not empty",
        "def first_difference(",
        "def _first_difference(",
        "os.rename(",  # Every folder made whole is made by atomic_dir.
    ],
)
def test_each_is_written_once(phrase):
    found = [
        str(path.relative_to(ROOT))
        for package in PACKAGES
        for path in (ROOT / package).rglob("*.py")
        if phrase in path.read_text()
    ]
    assert found == (["jaxclip/fileio.py"] if "_first" not in phrase else [])
