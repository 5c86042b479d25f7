"""The demo fits its AV-CLIP epochs to --minutes from the first epoch's time on this machine."""

import json

from experiments.demo.run import PLAN_FILE, clip_epochs


def test_the_epochs_are_the_budget_over_the_first_epoch_and_a_rerun_keeps_them(tmp_path):
    timed = []

    def first_epoch():
        timed.append(1)
        return 2.0  # Seconds.

    assert clip_epochs(tmp_path, 1.5, first_epoch) == 45  # 90 s / 2 s.
    assert json.loads((tmp_path / PLAN_FILE).read_text())["clip_epochs"] == 45
    assert clip_epochs(tmp_path, 10.0, first_epoch) == 45  # The rerun resumes the same plan.
    assert timed == [1]


def test_a_slow_machine_still_trains_three_epochs(tmp_path):
    assert clip_epochs(tmp_path, 0.1, lambda: 60.0) == 3


def test_a_run_made_before_the_plan_file_keeps_its_epochs(tmp_path):
    (tmp_path / "clip_run").mkdir()
    (tmp_path / "clip_run" / "run.json").write_text(json.dumps({"epochs": 70}))
    assert clip_epochs(tmp_path, 3.0, lambda: 1 / 0) == 70
