"""``bench inspect``'s parts at a small size: its world places every row on a video, and a
report of it draws a strip and a clip of every shown window."""

import numpy as np

from experiments.bench.inspect import _histograms, _report, _world


def test_the_bench_world_and_one_report(tmp_path):
    goals, rows, videos = _world(tmp_path, rows=200, goals=3, videos=2)
    with np.load(rows) as arrays:
        assert arrays["video"].shape == (200, 512)
        assert set(arrays["episode"].tolist()) == {0, 1}
        assert 0 <= arrays["start_s"].min() and arrays["start_s"].max() <= 11.0
    with np.load(goals) as arrays:
        assert arrays["goal"].shape == (3, 512)
    with_clips = _report(goals, rows, videos, tmp_path / "r", clips=True)
    without = _report(goals, rows, videos, tmp_path / "plain", clips=False)
    assert with_clips["windows"] == without["windows"] >= 8
    assert len(list((tmp_path / "r" / "clips").iterdir())) == with_clips["windows"]
    assert with_clips["bytes"] > without["bytes"] > 0
    svg, png = _histograms(2, (np.ones(400, int), [0.1, 0.2]))
    assert svg > 0 and png > 0
