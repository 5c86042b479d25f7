"""The numbers of ``steve-audio inspect``, without a report: neighbours of hand-built
embeddings against brute force, distinct moments, the tasks a goal reaches and the collapsed
groups worked out by hand, the map against an eigendecomposition, and the strips' and
figures' arithmetic. Milliseconds each."""

import math

import numpy as np
import pytest

from policy_bridge.inspect.figures import (
    STRIP_GAP,
    group_label,
    label_groups,
    strip_image,
    task_style,
)
from policy_bridge.inspect.histogram_svg import histogram_svg, shown_range
from policy_bridge.inspect.neighbours import (
    HISTOGRAM_BINS,
    NonFiniteRowError,
    distinct_moments,
    goal_cosines,
    nearest_rows,
    row_map,
    unit_rows,
)
from policy_bridge.inspect.page import goal_orders, heat_colour
from policy_bridge.inspect.reach import (
    collapsed_groups,
    goal_reach,
    task_reach,
    task_shares,
    top_share_count,
)
from policy_bridge.inspect.report import goal_labels
from policy_bridge.inspect.strips import clip_ticks, strip_offsets, strip_ticks, window_audio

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


def test_rows_with_nan_or_inf_are_refused_and_zero_rows_counted():
    rows = np.stack([basis(1), basis(0), basis(0, 1), basis(0), basis(1, 1)])
    found = nearest_rows(basis(1)[None], rows, k=2, chunk=2)
    assert found.zero_rows.tolist() == [1, 3]
    for bad in (np.nan, np.inf, -np.inf):
        broken = rows.copy()
        broken[3, 5] = bad
        with pytest.raises(NonFiniteRowError) as error:
            nearest_rows(basis(1)[None], broken, k=2, chunk=2)
        assert error.value.row == 3 and str(error.value) == "row 3 holds NaN or Inf"


def test_distinct_moments_by_hand():
    # Episode 0 windows at 0, 0.25, 0.5, 1.0, 1.75 s; episode 1 at 0.25 s.
    episode = np.array([0, 0, 0, 0, 0, 1])
    start = np.array([0.0, 0.25, 0.5, 1.0, 1.75, 0.25])
    ranked = np.array([1, 0, 2, 5, 3, 4])
    # Row 1 (0.25) kept; 0 and 2 are within a second of it; 5 is another video; 3 (1.0) is
    # 0.75 s from 0.25: the same moment; 4 (1.75) is 1.5 s away: kept.
    assert distinct_moments(ranked, episode, start, k=5).tolist() == [1, 5, 4]
    assert distinct_moments(ranked, episode, start, k=2).tolist() == [1, 5]
    # Exactly a window apart: two moments.
    assert distinct_moments(np.array([0, 3]), episode, start, k=2).tolist() == [0, 3]
    assert distinct_moments(np.array([3, 0]), episode, start, k=2).tolist() == [3, 0]
    # Rows that name no episode or time: every row a moment of its own.
    assert distinct_moments(ranked, None, start, k=4).tolist() == [1, 0, 2, 5]
    assert distinct_moments(ranked, episode, None, k=4).tolist() == [1, 0, 2, 5]
    assert distinct_moments(ranked, episode, start, k=3, window_seconds=0.2).tolist() == [1, 0, 2]
    # Row indices stay integers, even when nothing is ranked.
    for episodes in (episode, None):
        assert distinct_moments([], episodes, start, k=3).dtype == np.int64
        assert distinct_moments([2, 1], episodes, start, k=3).dtype == np.int64


def test_task_shares_and_the_top_share_count_by_hand():
    assert task_shares(["b", "a", "b", "c", "a", "b"]) == {"b": 0.5, "a": 1 / 3, "c": 1 / 6}
    assert list(task_shares(["z", "y"])) == ["y", "z"]  # A tie: by name.
    assert [top_share_count(n) for n in (1, 99, 100, 101, 100_000)] == [1, 1, 1, 2, 1000]


def test_a_goals_reach_by_hand():
    # Goal of task A whose 8 windows are 5 of B and 3 of A: flagged (3/8 < 1/2), top B.
    reach = goal_reach("A", ["B"] * 5 + ["A"] * 3, ["B", "C", "C"], {"A", "B", "C"})
    assert (reach.top_task, reach.margin, reach.own_share, reach.flagged) == (
        "B",
        0.25,
        0.375,
        True,
    )
    assert reach.record() == {
        "top_k_shares": {"B": 0.625, "A": 0.375},
        "top_share_shares": {"C": 0.666667, "B": 0.333333},
        "top_task": "B",
        "margin": 0.25,
        "own_task_share": 0.375,
        "flagged": True,
    }
    third = goal_reach("A", ["A", "B", "B"], ["A"], {"A", "B"}).record()
    assert (third["margin"], third["own_task_share"]) == (0.333333, 0.333333)
    half = goal_reach("A", ["A", "B"], ["A"], {"A", "B"})
    assert (half.own_share, half.flagged, half.margin) == (0.5, False, 0.0)
    alone = goal_reach("A", ["A"] * 4, ["A"], {"A"})
    assert (alone.margin, alone.flagged) == (1.0, False)
    # A goal whose task no row has: never flagged, its own share unknown.
    stranger = goal_reach("swim", ["A", "B"], ["A"], {"A", "B"})
    assert stranger.flagged is False and stranger.record()["own_task_share"] is None


def test_the_tasks_reach_by_hand():
    rows = {"A", "B"}
    reaches = [
        goal_reach("A", ["A", "A", "B", "B"], ["A"], rows),  # 2 of 4 own.
        goal_reach("A", ["B", "B"], ["B"], rows),  # 0 of 2 own: flagged.
        goal_reach("B", ["B"], ["B"], rows),
        goal_reach("swim", ["A"], ["A"], rows),
    ]
    table = task_reach(reaches, [4, 2, 1, 1])
    assert [entry.record() for entry in table] == [
        {"task": "A", "goals": 2, "own_share": round(2 / 6, 6), "flagged": 1},
        {"task": "B", "goals": 1, "own_share": 1.0, "flagged": 0},
        {"task": "swim", "goals": 1, "own_share": None, "flagged": 0},
    ]


def test_collapsed_groups_by_hand():
    # Goals at 0, 5, 9 and 50 degrees, and one at 180: cos 5 deg = 0.9962, cos 4 = 0.9976
    # join 0-5-9 (0 and 9: 0.9877, joined through 5); the rest stand alone.
    goals = np.stack([at_angle(a) for a in (0, 5, 9, 50, 180)])
    assert collapsed_groups(goal_cosines(goals)) == [[0, 1, 2]]
    assert collapsed_groups(goal_cosines(goals), threshold=0.999) == []
    far = np.stack([at_angle(a) for a in (0, 100, 2, 101, 200)])
    assert collapsed_groups(goal_cosines(far)) == [[0, 2], [1, 3]]
    assert collapsed_groups(goal_cosines(far[:1])) == []
    # At the threshold exactly: joined. Groups by their first goal: [0, 5] before [1, 2].
    edge = np.eye(6)
    edge[0, 5] = edge[5, 0] = 0.99
    edge[1, 2] = edge[2, 1] = 0.995
    assert collapsed_groups(edge) == [[0, 5], [1, 2]]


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
    counts[[0, 300]] = 1  # Three occupied bins, the first at -1: the range stops at -1.
    assert shown_range(counts, np.array([0.2])) == pytest.approx((-1.0, 0.555))
    points = np.array([[0.0, 0.0], [0.001, 0.0], [1.0, 1.0], [0.0, 0.002], [1.0, 1.005]])
    assert label_groups(points, near=0.01) == [[0, 1, 3], [2, 4]]
    assert label_groups(points, near=0.0001) == [[0], [1], [2], [3], [4]]
    assert group_label([0, 3, 5]) == "0, 3, 5"
    assert group_label(list(range(9))) == "0, 1, 2, 3, 4, 5 … (+3)"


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


def test_clip_ticks_and_window_audio_by_hand():
    floor = [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 31]  # The authors' linspace.
    assert clip_ticks(1.0, "floor").tolist() == [32 + t for t in floor]
    assert clip_ticks(np.float32(2.75), "stride").tolist() == list(range(88, 120, 2))
    waveform = np.arange(40_000, dtype=np.float32)
    audio = window_audio(waveform, 1.25)
    assert audio.dtype == np.float32 and audio.tolist() == list(range(20_000, 36_000))
    # Past the stream's end: silence, as the builder's features pad it.
    tail = window_audio(waveform, 2.0)
    assert tail[:8000].tolist() == list(range(32_000, 40_000)) and not tail[8000:].any()


def test_goal_orders_heat_colours_and_task_styles():
    summary = {
        "goals": [
            {"task": "b", "label": "b/1", "reach": {"margin": 0.5}},
            {"task": "a", "label": "a/2", "reach": {"margin": 0.5}},
            {"task": "a", "label": "a/1"},
            {"task": "c", "label": "c/1", "reach": {"margin": 0.25}},
        ]
    }
    assert goal_orders(summary) == {"task": [2, 1, 0, 3], "margin": [3, 0, 1, 2]}
    assert heat_colour(1.0) == "rgb(255,0,0)" and heat_colour(-1.0) == "rgb(0,0,255)"
    assert heat_colour(0.0) == "rgb(255,255,255)" and heat_colour(0.5) == "rgb(255,128,128)"
    assert heat_colour(-0.5) == "rgb(128,128,255)" and heat_colour(7) == "rgb(255,0,0)"
    assert heat_colour(-7) == "rgb(0,0,255)"
    styles = [task_style(n) for n in range(80)]
    assert len({(s["color"], s["marker"]) for s in styles}) == 80
    assert task_style(20)["color"] == task_style(0)["color"]
    assert task_style(20)["marker"] != task_style(0)["marker"]


def test_the_histogram_svg_draws_each_bin_and_mark():
    import xml.etree.ElementTree as ElementTree

    counts = np.zeros(len(HISTOGRAM_BINS) - 1, int)
    counts[[200, 210, 399]] = [1000, 1, 3]
    svg = histogram_svg(counts, [0.999, 0.05], "dig <x>")
    assert "dig &lt;x&gt;" in svg and "<x>" not in svg
    root = ElementTree.fromstring(svg)
    assert root.text is None and all(e.tail is None for e in root)  # Nothing between shapes.
    parts = [(e.tag.split("}")[1], e.attrib, e.text) for e in root]
    # By hand: shown from 0 - 0.05 to 1.0 (span 1.05) over 476 px from x = 22; heights are
    # log(1 + count) over log(1001) of 76 px, standing on y = 98.
    rects = [(a["x"], a["y"], a["width"], a["height"]) for tag, a, _ in parts if tag == "rect"]
    assert rects == [
        ("44.7", "22.0", "2.3", "76.0"),  # [0, 0.005): 22 + 476 * 0.05 / 1.05.
        ("67.3", "90.4", "2.3", "7.6"),  # [0.05, 0.055): 76 * log 2 / log 1001 = 7.63 tall.
        ("495.7", "82.8", "2.3", "15.2"),  # [0.995, 1): 76 * log 4 / log 1001 = 15.25 tall.
    ]
    lines = [(a["x1"], a["x2"], a["y1"], a["y2"]) for tag, a, _ in parts if tag == "line"]
    assert lines == [
        ("497.5", "497.5", "22", "98"),  # The mark at 0.999.
        ("67.3", "67.3", "22", "98"),
        ("22", "498", "98", "98"),  # The axis.
    ]
    texts = [(a["x"], a["y"], text) for tag, a, text in parts if tag == "text"]
    assert texts == [
        ("22", "114", "-0.05"),
        ("498", "114", "1.00"),
        ("260.0", "114", "cosine to each window (log counts)"),
        ("22", "14", "dig <x>: red lines, its 2 shown"),
    ]
    titles = [text for tag, _, text in parts if tag == "title"]
    assert titles == ["cosines of dig <x>"]
    assert "0.000 to 0.005: 1000 windows" in svg and "0.995 to 1.000: 3 windows" in svg
    assert svg.count("</rect>") == 3 and svg.endswith("</svg>")
    # The widest range, -1 to 1: a bin is 476 * 0.005 / 2 = 1.19 px wide.
    widest = histogram_svg(counts, [-1.0], "g")
    assert widest.count('width="1.2"') == 3 and 'x1="22.0"' in widest
