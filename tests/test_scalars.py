"""``--tensorboard DIR`` in one process, through ``ScalarLog``'s writer seam: a stand-in with
SummaryWriter's constructor records what the log asks of it. tests/test_tensorboard.py reads
real event files back from whole runs."""

import sys

import pytest

from jaxclip.errors import UserInputError
from jaxclip.train.scalars import ScalarLog, check_scalar_dir


class RecordingWriter:
    """SummaryWriter's constructor, ``add_scalar``, ``flush`` and ``close``, recorded."""

    def __init__(self, log_dir, purge_step=None):
        self.log_dir, self.purge_step, self.calls = log_dir, purge_step, []

    def add_scalar(self, tag, value, step):
        self.calls.append((tag, value, step))

    def flush(self):
        self.calls.append("flush")

    def close(self):
        self.calls.append("close")


def test_each_numeric_field_is_a_scalar_at_its_epoch_and_each_epoch_is_flushed(tmp_path):
    log = ScalarLog(tmp_path / "board", first_epoch=1, make_writer=RecordingWriter)
    assert (log.writer.log_dir, log.writer.purge_step) == (str(tmp_path / "board"), None)
    line = {"epoch": 3, "train_loss": 1.5, "steps": 7, "finished": True, "note": "x", "v": None}
    log.write(line)
    log.write({"epoch": 4, "train_loss": 1.25})
    log.close()
    assert log.writer.calls == [
        ("train_loss", 1.5, 3),
        ("steps", 7, 3),  # A whole number is a scalar; a bool, a string and a null are not.
        "flush",
        ("train_loss", 1.25, 4),
        "flush",
        "close",
    ]


def test_a_resume_purges_the_events_from_its_first_epoch_on(tmp_path):
    log = ScalarLog(tmp_path, first_epoch=4, make_writer=RecordingWriter)
    assert log.writer.purge_step == 4


def test_tensorboardx_writes_the_events_by_default(tmp_path):
    from tensorboardX import SummaryWriter

    log = ScalarLog(tmp_path / "board", first_epoch=1)
    log.write({"epoch": 1, "train_loss": 0.5})
    log.close()
    assert isinstance(log.writer, SummaryWriter)
    assert [p.name.split(".")[0] for p in (tmp_path / "board").iterdir()] == ["events"]


def test_a_scalar_folder_is_checked_only_when_asked_for(tmp_path, monkeypatch):
    check_scalar_dir(None)
    check_scalar_dir(tmp_path / "missing")  # Made when the run starts.
    (tmp_path / "taken").write_text("")
    with pytest.raises(UserInputError) as refused:
        check_scalar_dir(tmp_path / "taken")
    assert str(refused.value) == f"tensorboard {tmp_path / 'taken'}: exists and is not a directory"
    assert refused.value.fields == ("tensorboard",)
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # Its import now raises ImportError.
    check_scalar_dir(None)  # Not asked for: tensorboardX is not needed.
    with pytest.raises(UserInputError) as missing:
        check_scalar_dir(tmp_path / "missing")
    assert str(missing.value) == (
        "tensorboard needs tensorboardX: pip install 'steve-audio[tensorboard]' "
        "(or pip install tensorboardX)"
    )
    assert missing.value.fields == ("tensorboard",)
    assert missing.value.__cause__ is None and missing.value.__suppress_context__
