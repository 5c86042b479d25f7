"""The numbers of ``steve-audio inspect``, without a report: neighbours of hand-built
embeddings against brute force, the task confusion worked out by hand, the map against an
eigendecomposition, and the strips' and figures' arithmetic. Milliseconds each."""

import math

import numpy as np
import pytest

from policy_bridge.inspect.figures import STRIP_GAP, label_offsets, shown_range, strip_image
from policy_bridge.inspect.neighbours import (
    HISTOGRAM_BINS,
    goal_cosines,
    nearest_other_goal,
    nearest_rows,
    row_map,
    task_confusion,
    unit_rows,
)
from policy_bridge.inspect.report import goal_labels
from policy_bridge.inspect.strips import strip_offsets, strip_ticks

DIM = 512


def basis(*weights) -> np.ndarray:
    """A 512-d vector with ``weights`` as its first coordinates."""
    vector = np.zeros(DIM, np.float32)
    vector[: len(weights)] = weights
    return vector


def at_angle(degrees: float) -> np.ndarray:
    return basis(math.cos(math.radians(degrees)), math.sin(math.radians(degrees)))


# Planted by hand in one plane: task A at 0, 30 and 40 degrees, B at 5 and 90, C at 180.
PLANTED = {"A": [0, 30, 40], "B": [5, 90], "C": [180]}


def planted_goals():
    tasks = [task for task, angles in PLANTED.items() for _ in angles]
    goals = [at_angle(a) for angles in PLANTED.values() for a in angles]
    return np.stack(goals), tasks


def test_the_histogram_counts_every_row_in_its_bin():
    inside = basis(0.6025, math.sqrt(1 - 0.6025**2))
    rows = np.stack([basis(1), basis(-1), basis(0, 1), basis(0, 1), basis(0, 0, 1), inside])
    found = nearest_rows(basis(1)[None], rows, k=2, chunk=4)
    # Cosines 1, -1, 0, 0, 0, 0.6025: the last bin holds 1, the first -1, the one from 0 the
    # zeros, and [0.6, 0.605) the last row.
    counts = found.histogram[0]
    assert counts.sum() == 6
    assert counts[-1] == 1 and counts[0] == 1
    assert counts[200] == 3 and HISTOGRAM_BINS[200] == 0.0
    assert counts[320] == 1 and math.isclose(HISTOGRAM_BINS[320], 0.6)
    assert found.rows.tolist() == [[0, 5]]


@pytest.mark.parametrize("chunk", [1, 2, 3, 5, 8, 100])
def test_neighbours_do_not_depend_on_the_chunk(chunk):
    rng = np.random.default_rng(chunk)
    rows = rng.normal(size=(23, 16)).round(1)
    rows[7] = rows[3] * 2  # An exact tie with row 3.
    goals = rng.normal(size=(3, 16))
    goals[0] = rows[3]
    found = nearest_rows(goals, rows, k=5, chunk=chunk)
    # Brute force: every cosine, sorted by (-cosine, row).
    cosines = np.clip(unit_rows(goals) @ unit_rows(rows).T, -1, 1)  # 1 + 2e-16 is 1.
    for goal in range(3):
        order = sorted(range(23), key=lambda r: (-round(cosines[goal, r], 12), r))[:5]
        assert found.rows[goal].tolist() == order
        np.testing.assert_allclose(found.cosines[goal], cosines[goal, order], atol=1e-12)
        np.testing.assert_array_equal(
            found.histogram[goal], np.histogram(cosines[goal], HISTOGRAM_BINS)[0]
        )
    assert found.rows[0][:2].tolist() == [3, 7]


def test_k_outside_the_rows_and_zero_rows():
    with pytest.raises(ValueError):
        nearest_rows(basis(1)[None], np.stack([basis(1)]), k=2)
    with pytest.raises(ValueError):
        nearest_rows(basis(1)[None], np.stack([basis(1)]), k=0)
    assert unit_rows(np.zeros((1, 3))).tolist() == [[0.0, 0.0, 0.0]]


def test_task_confusion_by_hand():
    goals, tasks = planted_goals()
    cosines = goal_cosines(goals)
    # Nearest other goal: A0 -> B5 (5 deg), A30 -> A40, A40 -> A30, B5 -> A0, B90 -> A40
    # (50 deg), C180 -> B90 (90 deg).
    assert nearest_other_goal(cosines).tolist() == [3, 2, 1, 0, 2, 4]
    confusion = {entry.task: entry for entry in task_confusion(cosines, tasks)}
    assert [(e.goals, e.confused, e.confused_with) for e in confusion.values()] == [
        (3, 1, "B"),
        (2, 2, "A"),
        (1, 1, "B"),
    ]
    assert confusion["A"].share == pytest.approx(1 / 3)
    assert confusion["A"].record() == {
        "task": "A",
        "goals": 3,
        "confused": 1,
        "confused_with": "B",
        "share": 1 / 3,
    }


def test_the_task_that_takes_most_of_a_tasks_goals_is_named():
    # D's three goals: two nearest E's, one nearest F's; ties between tasks go by name.
    goals = np.stack([at_angle(a) for a in (0, 100, 200, 2, 102, 204)])
    tasks = ["D", "D", "D", "E", "E", "F"]
    confusion = {e.task: e for e in task_confusion(goal_cosines(goals), tasks)}
    assert (confusion["D"].confused, confusion["D"].confused_with) == (3, "E")
    goals = np.stack([at_angle(a) for a in (0, 100, 2, 102)])
    tie = {e.task: e for e in task_confusion(goal_cosines(goals), ["G", "G", "I", "H"])}
    assert (tie["G"].confused, tie["G"].confused_with) == (2, "H")
    with pytest.raises(ValueError):
        task_confusion(goal_cosines(goals[:1]), ["G"])


def test_goal_labels_are_short_and_unique():
    goals = {
        "task": ["dig", "dig", "swim", "goal"],
        "file": ["/p/dig/a.wav", "/q/dig/a.wav", "/p/s.wav", ""],
    }
    assert goal_labels(goals) == ["dig/a #0", "dig/a #1", "swim/s", "goal 3"]


def test_the_map_is_the_pca_of_unit_rows():
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(40, 6)) * [5, 2, 1, 0.5, 0.2, 0.1] + [3, 0, 0, 0, 0, 0]
    mapped = row_map(rows)
    unit = rows / np.linalg.norm(rows, axis=1, keepdims=True)
    centred = unit - unit.mean(axis=0)
    values, vectors = np.linalg.eigh(centred.T @ centred)  # Ascending.
    for axis, (value, vector) in enumerate(zip(values[::-1][:2], vectors.T[::-1][:2], strict=True)):
        assert abs(mapped.axes[axis] @ vector) == pytest.approx(1.0, abs=1e-9)
        assert mapped.axes[axis][np.argmax(np.abs(mapped.axes[axis]))] > 0  # The sign rule.
        assert mapped.explained[axis] == pytest.approx(value / values.sum())
    np.testing.assert_allclose(mapped.points, centred @ mapped.axes.T, atol=1e-12)
    np.testing.assert_allclose(mapped.place(rows[:3] * 7), mapped.points[:3], atol=1e-12)
    assert mapped.sample.tolist() == list(range(40))
    few = row_map(rows, max_rows=10, seed=1)
    assert len(few.sample) == 10 and len(set(few.sample)) == 10
    assert few.sample.tolist() == sorted(few.sample.tolist()) and few.points.shape == (10, 2)
    one = row_map(rows[:1])  # One row: no variance, no axes, nothing divided by zero.
    assert one.explained.tolist() == [0.0, 0.0] and one.points.tolist() == [[0.0, 0.0]]


def test_strip_offsets_and_ticks_by_hand():
    assert strip_offsets(4).tolist() == [0, 5, 10, 15]
    assert strip_offsets(1).tolist() == [0]
    assert strip_offsets(16).tolist() == list(range(16))
    assert strip_offsets(3).tolist() == [0, 8, 15]  # 7.5 rounds to even.
    for bad in (0, 17):
        with pytest.raises(ValueError) as error:
            strip_offsets(bad)
        assert str(error.value) == f"a strip shows 1 to 16 frames, not {bad}"
    # The window at 1.0 s starts on tick 32; floor's frames 0, 10, 20 and 31 of it.
    assert strip_ticks(1.0, "floor").tolist() == [32, 42, 52, 63]
    assert strip_ticks(1.0, "stride").tolist() == [32, 42, 52, 62]
    assert strip_ticks(np.float32(2.75), "floor", 2).tolist() == [88, 119]


def test_strip_image_and_figure_helpers():
    frames = [np.full((2, 3, 3), value, np.uint8) for value in (10, 20, 30)]
    image = strip_image(frames)
    assert image.shape == (2, 3 * 3 + 2 * STRIP_GAP, 3)
    assert (
        image[0, :, 0].tolist()
        == [10] * 3 + [255] * STRIP_GAP + [20] * 3 + [255] * STRIP_GAP + [30] * 3
    )
    counts = np.zeros(len(HISTOGRAM_BINS) - 1, int)
    counts[[200, 210]] = 1  # Cosines in [0, 0.005) and [0.05, 0.055).
    assert shown_range(counts, np.array([0.3])) == pytest.approx((-0.05, 0.35))
    assert shown_range(counts, np.array([0.01]), margin=0.0) == pytest.approx((0.0, 0.055))
    assert shown_range(np.zeros_like(counts), np.array([0.99, 0.5])) == pytest.approx((0.45, 1.0))
    points = np.array([[0.0, 0.0], [0.001, 0.0], [1.0, 1.0], [0.0, 0.002]])
    assert label_offsets(points, near=0.01) == [(4.0, 4.0), (4.0, 13.0), (4.0, 4.0), (4.0, 22.0)]


def overshooting_rows() -> np.ndarray:
    """Rows whose unit self-products round past 1 (and their negations' past -1): 63 of the
    first 200 normal draws of seed 0 do."""
    rows = np.random.default_rng(0).normal(size=(200, DIM))
    unit = unit_rows(rows)
    assert (np.sum(unit * unit, axis=1) > 1).any()  # The case the clip is for.
    return rows


def test_cosines_stay_in_minus_one_to_one():
    rows = overshooting_rows()
    cosines = goal_cosines(np.concatenate([rows, -rows]))
    assert cosines.max() == 1.0 and cosines.min() == -1.0
    found = nearest_rows(rows, np.concatenate([rows, -rows]), k=1)
    assert found.histogram.sum(axis=1).tolist() == [400] * 200  # Nothing fell off the ends.
    assert found.histogram[:, -1].min() >= 1 and found.histogram[:, 0].min() >= 1
    assert found.cosines.max() == 1.0


def test_k_from_one_to_every_row_and_the_chunks_reported():
    rows = np.stack([basis(1), basis(0, 1), basis(1, 1), basis(-1)])
    assert nearest_rows(basis(1)[None], rows, k=1).rows.tolist() == [[0]]
    every = nearest_rows(basis(1)[None], rows, k=4, chunk=3)
    assert every.rows.tolist() == [[0, 2, 1, 3]]
    assert every.rows.dtype == np.int64 and every.histogram.dtype == np.int64
    seen = []
    nearest_rows(basis(1)[None], rows, k=2, chunk=3, on_chunk=seen.append)
    assert seen == [3, 1]
    for k in (0, 5):
        with pytest.raises(ValueError) as error:
            nearest_rows(basis(1)[None], rows, k=k)
        assert str(error.value) == f"k = {k} must be between 1 and the 4 rows"


def test_unit_rows_by_hand():
    unit = unit_rows(np.array([[0.3, 0.4], [0.0, 0.0], [6.0, 8.0]], np.float32))
    assert unit.dtype == np.float64
    np.testing.assert_allclose(unit, [[0.6, 0.8], [0.0, 0.0], [0.6, 0.8]], rtol=1e-7)


def test_the_map_axis_sign_and_a_small_variance():
    # Rows far out along e2, spread along (0.3, -0.95): the first axis is that direction,
    # turned so that its largest coordinate (the second) is positive.
    direction = basis(0.3, -0.95)
    rows = np.stack([basis(0, 0, 10) + t * direction for t in (-1.0, -0.5, 0.0, 0.5, 1.0)])
    first = row_map(rows).axes[0]
    assert first[1] > 0 and first[0] < 0
    # Two unit rows 0.1 rad apart: a total variance of 2 sin(0.05)^2 < 1, all on one axis.
    pair = row_map(np.stack([at_angle(0.0), at_angle(math.degrees(0.1))]))
    np.testing.assert_allclose(pair.explained, [1.0, 0.0], atol=1e-12)


def test_the_map_draws_its_sample_without_repeats_from_seed_zero():
    rows = np.random.default_rng(3).normal(size=(12, 6))
    drawn = row_map(rows, max_rows=10)
    assert len(set(drawn.sample.tolist())) == 10
    assert drawn.sample.tolist() == row_map(rows, max_rows=10, seed=0).sample.tolist()
    assert drawn.sample.tolist() != row_map(rows, max_rows=10, seed=1).sample.tolist()


def test_two_goals_compare_and_the_most_frequent_other_task_is_named():
    pair = task_confusion(goal_cosines(np.stack([at_angle(0), at_angle(10)])), ["x", "y"])
    assert [(e.task, e.confused, e.confused_with) for e in pair] == [("x", 1, "y"), ("y", 1, "x")]
    # A's goals sit nearest Z, Z and B: Z is named though B comes first by name. Q's two
    # goals are each other's nearest: no confusion, no task named.
    goals = np.stack([at_angle(a) for a in (0, 100, 200, 3, 103, 205, 208, 300, 301)])
    tasks = ["A", "A", "A", "Z", "Z", "B", "Z", "Q", "Q"]
    confusion = {e.task: e for e in task_confusion(goal_cosines(goals), tasks)}
    assert (confusion["A"].confused, confusion["A"].confused_with) == (3, "Z")
    assert confusion["A"].share == 1.0
    assert (confusion["Q"].confused, confusion["Q"].confused_with) == (0, None)
    with pytest.raises(ValueError) as error:
        task_confusion(goal_cosines(goals[:1]), ["A"])
    assert str(error.value) == "comparing prompts needs at least two goals"
