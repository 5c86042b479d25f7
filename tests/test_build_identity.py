"""The pure checks behind one build per DS/, the merge and the rerun: differences named by hand,
shard arrays, video holes and held frames, folder links, channel layouts. Every expected value
is written out here."""

import os
from pathlib import Path

import pytest

from jaxclip.data.dataset_dir import array_length_problem
from jaxclip.fileio import first_difference
from policy_bridge.dataset.build_identity import (
    build_difference,
    difference_detail,
    stored_settings,
    video_list_difference,
)
from policy_bridge.dataset.merge import foreign_entry
from policy_bridge.dataset.sources import find_videos, video_identity
from policy_bridge.media.timeline import video_holes


def test_first_difference_walks_keys_in_order_and_lists_by_index():
    assert first_difference({"a": 1, "b": [1, 2]}, {"a": 1, "b": [1, 2]}) is None
    assert first_difference({"b": 2, "a": 1}, {"a": 0, "b": 3}) == ("a", 1, 0)
    assert first_difference({"x": {"y": [0, 5]}}, {"x": {"y": [0, 6]}}) == ("x.y[1]", 5, 6)
    assert first_difference({"a": 1}, {"a": 1, "b": 2}) == ("b", None, 2)
    assert first_difference([1, 2], [1, 2, 3]) == (" length", 2, 3)
    # JSON's 1 and 1.0 are one number to Python, not to a manifest: True is not 1 either.
    assert first_difference({"a": 1}, {"a": 1.0}) == ("a", 1, 1.0)
    assert first_difference({"a": True}, {"a": 1}) == ("a", True, 1)
    # Values of different kinds differ as wholes.
    assert first_difference({"a": [1]}, {"a": 5}) == ("a", [1], 5)
    assert first_difference({"a": {"b": 1}}, {"a": None}) == ("a", {"b": 1}, None)
    assert first_difference({"XY": {"Xb": 1}}, {"XY": {"Xb": 2}}) == ("XY.Xb", 1, 2)


def test_difference_detail_names_the_key_and_both_values():
    assert difference_detail({"overlap": 0.75}, {"overlap": 0.5}) == (
        "overlap is 0.75 there, 0.5 now"
    )
    assert difference_detail({"r": "linear"}, {"r": "area"}, ("here", "in shard 0")) == (
        "r is 'linear' here, 'area' in shard 0"
    )
    assert difference_detail({"a": 1}, {"a": 1}) is None


def test_settings_added_since_read_as_what_built_them():
    old = {"settings": {"overlap": 0.75}}
    assert stored_settings(old) == {
        "overlap": 0.75,
        "encoder_precision": "float32",
        "held_frame_seconds": 0.0,  # Before held frames: every long gap was a hole.
    }
    assert stored_settings({"settings": {"held_frame_seconds": 0.25}})["held_frame_seconds"] == 0.25
    assert stored_settings({"settings": None}) is None  # Not a manifest's: left to its reader.


LIST = [["/v/a.mp4", 10, 100], ["/v/b.mp4", 20, 200], ["/v/c.mp4", 30, 300]]


@pytest.mark.parametrize(
    ("other", "expected"),
    [
        (LIST, None),
        ([LIST[0], ["/v/x.mp4", 20, 200], LIST[2]], "episode 1 is /v/b.mp4 there, /v/x.mp4 now"),
        ([LIST[0], LIST[1], ["/v/c.mp4", 31, 300]], "/v/c.mp4 has size 30 there, 31 now"),
        ([LIST[0], LIST[1], ["/v/c.mp4", 30, 301]], "/v/c.mp4 has mtime_ns 300 there, 301 now"),
        (LIST[:2], "3 videos there, 2 now"),
        ([*LIST, ["/v/d.mp4", 1, 1]], "3 videos there, 4 now"),
    ],
)
def test_video_list_difference_names_the_first_video(other, expected):
    assert video_list_difference(LIST, other) == expected


def shard_manifest(count=2, settings=None, encoders=None, video_list=LIST):
    shard = {"index": 0, "count": count, "videos": 3}
    if video_list is not None:
        shard["video_list"] = video_list
    return {
        "settings": settings or {"overlap": 0.75, "encoder_precision": "float32"},
        "encoders": encoders or {"ast": {"hash": "a1"}},
        "shard": shard,
    }


def test_build_difference_checks_count_settings_encoders_then_videos():
    base = shard_manifest()
    assert build_difference(base, shard_manifest()) is None
    assert build_difference(base, shard_manifest(count=3)) == "2 shards there, 3 now"
    other_settings = shard_manifest(settings={"overlap": 0.5, "encoder_precision": "float32"})
    assert build_difference(base, other_settings) == "settings: overlap is 0.75 there, 0.5 now"
    other_encoders = shard_manifest(encoders={"ast": {"hash": "b2"}})
    assert build_difference(base, other_encoders) == "encoders: ast.hash is 'a1' there, 'b2' now"
    renamed = shard_manifest(video_list=[LIST[0], ["/v/b2.mp4", 20, 200], LIST[2]])
    assert build_difference(base, renamed) == "videos: episode 1 is /v/b.mp4 there, /v/b2.mp4 now"
    # The count is named first when everything differs.
    assert build_difference(base, shard_manifest(count=4, settings={"overlap": 0.1})) == (
        "2 shards there, 4 now"
    )
    # The merge names the two sides its own way.
    labels = ("here", "in shard 0")
    assert build_difference(base, other_settings, labels) == (
        "settings: overlap is 0.75 here, 0.5 in shard 0"
    )
    assert build_difference(base, renamed, labels) == (
        "videos: episode 1 is /v/b.mp4 here, /v/b2.mp4 in shard 0"
    )
    assert build_difference(base, shard_manifest(count=3), labels) == "2 shards here, 3 in shard 0"
    # A manifest from before video lists is compared on the rest.
    assert build_difference(base, shard_manifest(video_list=None)) is None


@pytest.mark.parametrize(
    ("lengths", "rows", "expected"),
    [
        ({"audio": 5, "video": 5, "episode": 5, "start_s": 5}, 5, None),
        ({"audio": 5, "video": 5, "episode": 5, "start_s": 5, "task": 5}, 5, None),
        (
            {"audio": 5, "video": 5, "episode": 5, "start_s": 4},
            5,
            "its arrays disagree in length (audio 5, episode 5, start_s 4, video 5)",
        ),
        (
            {"audio": 5, "video": 5, "episode": 5, "start_s": 5, "task": 6},
            5,
            "its arrays disagree in length (audio 5, episode 5, start_s 5, task 6, video 5)",
        ),
        (
            {"audio": 4, "video": 4, "episode": 4, "start_s": 4},
            5,
            "its shard holds 4 rows, the manifest says 5",
        ),
        (  # More rows than the manifest accepted is not a whole shard either.
            {"audio": 6, "video": 6, "episode": 6, "start_s": 6},
            5,
            "its shard holds 6 rows, the manifest says 5",
        ),
        ({"audio": 5, "video": 5, "episode": 5}, 5, "its shard has no 'start_s' array"),
        ({}, 5, "its shard has no 'audio' array"),
    ],
)
def test_array_length_problem(lengths, rows, expected):
    assert array_length_problem(lengths, {"rows": rows}) == expected


STEADY_THEN_GAP = [2.0 - 2 / 30, 2.0 - 1 / 30, 2.0, 2.1, 2.1 + 1 / 30]


@pytest.mark.parametrize(
    ("times", "period", "held", "expected"),
    [
        # 30 fps with one 100 ms gap (2.0 -> 2.1): a hole under the old rule (held 0: gaps
        # over a period plus 20 ms), a held frame under 0.25 s.
        (STEADY_THEN_GAP, 1 / 30, 0.0, [(2.0 + 1 / 30, 2.1)]),
        (STEADY_THEN_GAP, 1 / 30, 0.25, []),
        # 30 ms gap at 30 fps: within a period plus the 20 ms jitter, no hole even at 0.
        ([0.0, 0.03, 0.06], 1 / 30, 0.0, []),
        # The limit is the larger of a period plus 20 ms (53.3 ms here) and the held limit: a
        # 54 ms gap is a hole at a 50 ms held limit, a 53 ms gap is none.
        ([0.0, 0.054], 1 / 30, 0.05, [(1 / 30, 0.054)]),
        ([0.0, 0.053], 1 / 30, 0.0, []),
        # Exactly the held limit holds; one millisecond more is a hole.
        ([0.0, 0.25], 1 / 30, 0.25, []),
        ([0.0, 0.251], 1 / 30, 0.25, [(1 / 30, 0.251)]),
        # A 1 fps stream: its own period is the limit, so its frames are no holes.
        ([0.0, 1.0, 2.0, 3.5], 1.0, 0.25, [(3.0, 3.5)]),
    ],
)
def test_video_holes_by_hand(times, period, held, expected):
    holes = video_holes(times, period, held)
    assert len(holes) == len(expected)
    for (a, b), (x, y) in zip(holes, expected, strict=True):
        assert a == pytest.approx(x, abs=1e-12) and b == pytest.approx(y, abs=1e-12)


def touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x")
    return path


def test_find_videos_follows_links_to_folders_once_and_lists_loops(tmp_path):
    root, disk = tmp_path / "videos", tmp_path / "disk"
    touch(root / "a.mp4")
    touch(root / "sub" / "b.MKV")
    touch(root / "sub" / "notes.txt")
    touch(disk / "c.webm")
    touch(disk / "deeper" / "d.mov")
    os.symlink(disk, root / "linked")  # A mounted disk linked into the folder.
    os.symlink(disk, root / "sub" / "again")  # The same disk through a second link.
    os.symlink(root, disk / "deeper" / "up")  # A link back up: a loop.
    found = find_videos(root)
    assert found.videos == [
        root / "a.mp4",
        root / "linked" / "c.webm",
        root / "linked" / "deeper" / "d.mov",
        root / "sub" / "b.MKV",
    ]
    assert found.skipped_folders == [
        {
            "path": str(root / "linked" / "deeper" / "up"),
            "reason": f"a link back to {root}, a folder it is inside (a loop)",
        },
        {
            "path": str(root / "sub" / "again"),
            "reason": f"the same folder as {root / 'linked'}, searched already",
        },
    ]


def test_find_videos_keeps_odd_entries_for_the_build_to_skip(tmp_path):
    root = tmp_path / "videos"
    (root / "dir.mp4").mkdir(parents=True)  # A directory with a video's name...
    touch(root / "dir.mp4" / "inside.mp4")  # ... is listed and still searched.
    os.symlink(tmp_path / "nowhere.mp4", root / "dangling.mp4")
    os.symlink(root / "self_loop", root / "self_loop")  # A link to itself: not a folder.
    assert find_videos(root).videos == [
        root / "dangling.mp4",
        root / "dir.mp4",
        root / "dir.mp4" / "inside.mp4",
    ]
    assert find_videos(root).skipped_folders == []


def test_video_identity_is_path_size_and_mtime(tmp_path):
    video = touch(tmp_path / "a.mp4")
    os.utime(video, ns=(1, 123_456_789))
    os.symlink(video, tmp_path / "link.mp4")
    assert video_identity(video) == [str(video), 1, 123_456_789]
    assert video_identity(tmp_path / "link.mp4") == [str(video), 1, 123_456_789]  # Resolved.
    os.symlink(tmp_path / "gone.mp4", tmp_path / "dangling.mp4")
    assert video_identity(tmp_path / "dangling.mp4") == [str(tmp_path / "dangling.mp4"), None, None]


def test_foreign_entry_allows_only_what_a_merge_writes(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    assert foreign_entry(out, is_input=False) is None
    (out / "manifest.json").write_text("{}")
    (out / ".lock").write_text("1")
    touch(out / "shards" / "00003.npz")
    touch(out / "shards" / ".00004.npz.tmp")
    assert foreign_entry(out, is_input=False) is None
    touch(out / "manifest.shard-0-of-2.json")
    assert foreign_entry(out, is_input=False) == "manifest.shard-0-of-2.json"
    assert foreign_entry(out, is_input=True) is None  # The input's own shard manifests.
    touch(out / "shards" / "notes.txt")
    assert foreign_entry(out, is_input=True) == "shards/notes.txt"
    (out / "shards" / "notes.txt").unlink()
    touch(out / "results.csv")
    assert foreign_entry(out, is_input=True) == "results.csv"


def test_layout_names_stand_for_unordered_channel_counts():
    import av

    from policy_bridge.media.audio_io import layout_name

    # ffmpeg's own default layouts for each count (av_channel_layout_default).
    for unordered, named in (("1C", "mono"), ("2C", "stereo"), ("6C", "5.1"), ("8C", "7.1")):
        assert av.AudioLayout(unordered).name == f"{unordered[0]} channels"  # As MKV's PCM.
        assert layout_name(av.AudioLayout(unordered)) == named
    assert layout_name(av.AudioLayout("5.1(side)")) == "5.1(side)"  # A named one stays.
    assert layout_name(av.AudioLayout("quad")) == "quad"


def test_pcm_in_mkv_records_its_layout_by_name(tmp_path):
    from experiments.synthetic_video import write_video
    from policy_bridge.media.audio_io import decode_audio

    for layout in ("stereo", "5.1"):
        path = write_video(tmp_path / f"{layout}.mkv", 1.0, layout=layout, audio_codec="pcm_s16le")
        track = decode_audio(path)
        assert (track.layout, track.channels) == (layout, 2 if layout == "stereo" else 6)
