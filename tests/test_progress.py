"""Progress on a terminal is tqdm's bar; in a log it is plain lines, one per update."""

import io

import pytest
from tqdm import tqdm

import jaxclip.progress
from jaxclip.progress import LineProgress, progress
from tests.conftest import SMALL_NET


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_terminal_gets_tqdm_and_a_file_gets_lines():
    assert isinstance(progress(total=3, file=Terminal()), tqdm)
    assert isinstance(progress(total=3, file=io.StringIO()), LineProgress)


def test_each_update_is_one_line_with_its_count_and_postfix(monkeypatch):
    monkeypatch.setattr(jaxclip.progress, "LINE_INTERVAL_S", 0.0)
    log = io.StringIO()
    with progress(total=3, initial=1, desc="train", unit="epoch", file=log) as bar:
        for loss in ("0.5", "0.25"):
            bar.set_postfix({"loss": loss}, refresh=False)
            bar.update(1)
    lines = log.getvalue().splitlines()
    assert [line.split(", ")[0] for line in lines] == ["train: 2/3 epoch", "train: 3/3 epoch"]
    assert [line.split(", ")[-1] for line in lines] == ["loss=0.5", "loss=0.25"]
    assert "\r" not in log.getvalue()


def test_lines_are_held_to_one_a_second_but_the_last_is_always_shown():
    log = io.StringIO()
    for _ in progress(range(50), desc="goal", unit="wav", file=log):
        pass
    lines = log.getvalue().splitlines()
    assert lines[0].startswith("goal: 1/50 wav") and lines[-1].startswith("goal: 50/50 wav")
    assert len(lines) == 2  # Fifty quick updates inside one second.


def test_a_bar_closed_early_prints_where_it_stopped():
    log = io.StringIO()
    bar = progress(desc="build", unit="video", file=log)
    for _ in range(4):
        bar.update(1)
    bar.close()
    assert log.getvalue().splitlines()[-1].startswith("build: 4 video")


def test_disabled_prints_nothing():
    log = io.StringIO()
    with progress(total=2, file=log, disable=True) as bar:
        bar.update(2)
    assert log.getvalue() == ""


def test_a_training_log_has_no_carriage_returns(cli, synthetic_files, tmp_path):
    result = cli(
        "train-clip", "--train", synthetic_files["train"], "--out", tmp_path / "run",
        "--epochs", "3", "--batch-size", "128", *SMALL_NET,
    )  # fmt: skip
    assert result.code == 0, result.err
    assert "\r" not in result.err
    last = [line for line in result.err.splitlines() if "3/3 epoch" in line]
    assert len(last) == 1 and "loss=" in last[0] and "samples/s=" in last[0], result.err


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_hugging_face_draws_no_bars_when_we_save_and_load_ast(cli, tmp_path, capsys):
    from policy_bridge.models.ast_model import load_ast

    result = cli("encoders", "random", "--out", tmp_path / "enc", "--seed", "1")
    assert result.code == 0, result.err
    load_ast(tmp_path / "enc" / "ast")
    err = result.err + capsys.readouterr().err
    assert "Writing model shards" not in err and "Loading weights" not in err
