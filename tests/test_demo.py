"""The demo fits its AV-CLIP epochs to --minutes from the first epoch's time on this machine,
and says, measured, whether its goals collapsed."""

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


def test_the_demo_says_when_its_goals_collapsed_and_where():
    from experiments.demo.bridge import collapse_lines

    goal = {"task": "dig", "neighbours": [{"cosine": 0.0451}], "reach": {"top_task": "swim"}}
    summary = {
        "goals": [goal, {**goal, "task": "swim"}],
        "collapsed": [{"goals": [0, 1], "labels": ["dig/a", "swim/b"], "min_cosine": 0.99912}],
        "goal_cosines": [[1.0, 0.99912], [0.99912, 1.0]],
    }
    stages = {"AST logits": 0.99, "audio-CLIP": 0.995, "goals": 0.9991}
    lines = collapse_lines(summary, stages)
    assert lines[0] == (
        "nearest window's cosine per goal: 0.045, 0.045; top task of each goal's windows: "
        "dig -> swim, swim -> swim"
    )
    assert lines[1].startswith("the goals collapsed: 2 goals (dig/a, swim/b) are at cosine 0.9991")
    assert lines[2].startswith(
        "why: the prompts' lowest cosine at each stage is AST logits 0.9900, audio-CLIP "
        "0.9950, goals 0.9991."
    )
    apart = {**summary, "collapsed": [], "goal_cosines": [[1.0, 0.25], [0.25, 1.0]]}
    assert (
        collapse_lines(apart)[1] == "the goals differ: their lowest cosine to each other is 0.2500"
    )
