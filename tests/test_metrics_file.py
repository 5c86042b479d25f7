"""``metrics.jsonl`` is strict JSON: a NaN or infinite metric is written as ``null`` and read
back as NaN, and a file written with Python's bare ``NaN`` still reads."""

import json
import math

import pytest

from jaxclip.train.rundir import METRICS_FILE, append_metrics, read_metrics, write_metrics


def strict(line: str) -> dict:
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(line, parse_constant=refuse)


def test_non_finite_metrics_are_null_and_read_back_as_nan(tmp_path):
    write_metrics(tmp_path, [{"epoch": 1, "train_loss": 0.5, "val_loss": math.nan}])
    append_metrics(tmp_path, {"epoch": 2, "train_loss": math.inf, "val_loss": -math.inf, "n": 3})
    lines = (tmp_path / METRICS_FILE).read_text().splitlines()
    assert [strict(line) for line in lines] == [
        {"epoch": 1, "train_loss": 0.5, "val_loss": None},
        {"epoch": 2, "n": 3, "train_loss": None, "val_loss": None},
    ]
    first, second = read_metrics(tmp_path)
    assert first["train_loss"] == 0.5 and math.isnan(first["val_loss"])
    assert math.isnan(second["train_loss"]) and second["n"] == 3 and second["epoch"] == 2


def test_a_file_with_bare_nan_still_reads(tmp_path):
    (tmp_path / METRICS_FILE).write_text('{"epoch": 1, "val_loss": NaN}\n')
    (record,) = read_metrics(tmp_path)
    assert record["epoch"] == 1 and math.isnan(record["val_loss"])


def test_lines_are_sorted_compact_strict_json():
    from jaxclip.train.rundir import metrics_line

    assert metrics_line({"val_loss": 0.25, "epoch": 3}) == '{"epoch": 3, "val_loss": 0.25}\n'


def test_a_non_finite_value_the_writer_cannot_map_is_refused_not_written_as_bare_nan():
    from jaxclip.train.rundir import metrics_line

    # Only top-level floats become null; a nested NaN must fail loudly rather than be written
    # as Python's bare NaN, which strict readers refuse.
    try:
        metrics_line({"epoch": 1, "per_lane": [math.nan]})
    except ValueError:
        return
    raise AssertionError("a nested NaN was written")


def test_a_torn_last_line_is_dropped_with_one_warning(tmp_path, capsys):
    path = tmp_path / METRICS_FILE
    path.write_text('{"epoch": 1, "val_loss": 0.5}\n\n{"epoch": 2, "val_lo')
    assert read_metrics(tmp_path) == [{"epoch": 1, "val_loss": 0.5}]
    assert capsys.readouterr().err == f"warning: {path}: dropped a torn last line\n"


def test_a_bad_line_before_the_last_is_an_error_naming_its_number(tmp_path):
    from jaxclip.errors import UserInputError

    path = tmp_path / METRICS_FILE
    path.write_text('{"epoch": 1}\n{"epoch": \n{"epoch": 3}\n')
    with pytest.raises(UserInputError) as error:
        read_metrics(tmp_path)
    assert str(error.value) == f"{path}: line 2 is not valid JSON"


@pytest.mark.parametrize(
    ("text", "number"),
    [('{"epoch": 1}\n{"epoch": "2"}\n', 2), ('[1, 2]\n{"epoch": 2}\n', 1), ('{"n": 1}\n', 1)],
)
def test_a_record_without_an_integer_epoch_is_an_error_naming_its_line(tmp_path, text, number):
    from jaxclip.errors import UserInputError

    path = tmp_path / METRICS_FILE
    path.write_text(text)
    with pytest.raises(UserInputError) as error:
        read_metrics(tmp_path)
    assert str(error.value) == f"{path}: line {number} has no integer 'epoch'"


def test_a_file_that_is_not_utf8_is_an_error_naming_it(tmp_path):
    from jaxclip.errors import UserInputError

    path = tmp_path / METRICS_FILE
    path.write_bytes(b'{"epoch": 1, "note": "\xff"}\n')
    with pytest.raises(UserInputError) as error:
        read_metrics(tmp_path)
    assert str(error.value) == f"{path}: not UTF-8 text"


def test_no_file_is_no_records(tmp_path):
    assert read_metrics(tmp_path) == []
