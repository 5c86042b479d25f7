"""``metrics.jsonl`` is strict JSON: a NaN or infinite metric is written as ``null`` and read
back as NaN, and a file written with Python's bare ``NaN`` still reads."""

import json
import math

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
