"""A build's manifest decisions on manifests and folders written by hand: where a build may
start, when the one on disk is this build's to continue, which finished shards still hold,
and the totals. The expected refusals and totals are worked out here from what was written."""

import json

import numpy as np
import pytest

from experiments.cli.arguments import flag_of
from jaxclip.data.dataset_dir import shard_path
from jaxclip.errors import UserInputError
from policy_bridge.dataset import manifest as m


def source(episode, status="pending", content=None, **fields):
    return {
        "path": f"/v/{episode}.mp4",
        "episode": episode,
        "status": status,
        "hash": content or f"h{episode}",
        **fields,
    }


# This run's settings: a manifest's {"overlap": 0.75}, with the settings added since.
NOW = {"overlap": 0.75, "held_frame_seconds": 0.0, "encoder_precision": "float32"}


def build(sources, settings=None, encoders=None, **fields):
    return {
        "settings": {"overlap": 0.75} if settings is None else settings,
        "encoders": {"ast": "a"} if encoders is None else encoders,
        "sources": sources,
        **fields,
    }


def write(folder, name, manifest):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(json.dumps(manifest))


def write_rows(folder, episode, rows):
    path = shard_path(folder, episode)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = ("audio", "video", "episode", "start_s")
    np.savez(path, **{name: np.zeros((rows, 2), np.float32) for name in columns})


def test_a_shard_is_every_count_th_episode_from_its_index_with_its_own_files():
    shard = m.Shard(1, 3)
    assert shard.episodes(8) == [1, 4, 7]
    assert m.Shard(0, 3).episodes(3) == [0]
    assert m.Shard(2, 3).episodes(2) == []
    assert shard.manifest_name == "manifest.shard-1-of-3.json"
    assert shard.lock_file == ".lock.shard-1-of-3"


def test_a_rerun_with_other_settings_or_encoders_is_refused_naming_the_difference(tmp_path):
    sources = [source(0)]
    there = build(sources, settings={"overlap": 0.5})
    with pytest.raises(UserInputError) as raised:
        m.check_resumable(there, NOW, {"ast": "a"}, sources, tmp_path)
    assert raised.value.render(flag_of) == (
        f"{tmp_path}: was built with other settings (overlap is 0.5 there, 0.75 now); "
        "use a new --out or the same settings"
    )
    there = build(sources)
    with pytest.raises(UserInputError, match=r"other encoders \(ast is 'a' there, 'b' now\)"):
        m.check_resumable(there, NOW, {"ast": "b"}, sources, tmp_path)
    # A setting added since the manifest was written counts as what the build did then.
    m.check_resumable(build(sources), NOW, {"ast": "a"}, sources, tmp_path)
    with pytest.raises(UserInputError, match=r"held_frame_seconds is 0.0 there, 0.25 now"):
        held = {**NOW, "held_frame_seconds": 0.25}
        m.check_resumable(build(sources), held, {"ast": "a"}, sources, tmp_path)


def test_a_rerun_from_other_videos_names_the_first_of_each_kind_and_how_many_more(tmp_path):
    there = build([source(0), source(1), source(2), source(3)])
    now = [source(0, content="new"), source(2), source(5), source(6), source(7)]
    with pytest.raises(UserInputError) as raised:
        m.check_resumable(there, NOW, {"ast": "a"}, now, tmp_path)
    assert raised.value.render(flag_of) == (
        f"{tmp_path}: was built from other videos (new: /v/5.mp4 and 2 more; gone: /v/1.mp4 "
        f"and 1 more; changed: /v/0.mp4); use a new --out, or delete {tmp_path} to build it "
        "again from these"
    )
    with pytest.raises(UserInputError, match=r"other videos \(gone: /v/3.mp4\);"):
        m.check_resumable(there, NOW, {"ast": "a"}, there["sources"][:3], tmp_path)
    m.check_resumable(there, NOW, {"ast": "a"}, there["sources"], tmp_path)


def test_finished_shards_are_checked_and_a_bad_one_is_set_back_to_pending(tmp_path, capsys):
    write_rows(tmp_path, 0, 3)
    write_rows(tmp_path, 2, 4)  # The manifest says 5.
    manifest = build([
        source(0, "done", rows=3),
        source(1, "done", rows=2),  # No shard.
        source(2, "done", rows=5),
        source(3, "skipped", reason="short"),
        source(4, "pending"),
    ])  # fmt: skip
    assert m.verify_finished(manifest, tmp_path) == ["/v/1.mp4", "/v/2.mp4"]
    statuses = [s["status"] for s in manifest["sources"]]
    assert statuses == ["done", "pending", "pending", "skipped", "pending"]
    assert [("rows" in s) for s in manifest["sources"]] == [True, False, False, False, False]
    err = capsys.readouterr().err
    assert "warning: /v/1.mp4: its shard is missing; building it again" in err
    assert "warning: /v/2.mp4: " in err and "/v/0.mp4" not in err
    assert m.pending_sources(manifest) == [manifest["sources"][i] for i in (1, 2, 4)]
    assert m.verify_finished(build([source(0, "skipped", reason="x")]), tmp_path) == []


def test_what_a_shard_with_nothing_to_build_says():
    shard = m.Shard(3, 4)
    empty = build([], shard={"videos": 2})
    assert m.nothing_to_build(shard, empty) == (
        "shard 3 of 4: no videos to build (4 shards for 2 videos)"
    )
    copies = build([source(3, "duplicate", duplicate_of=0), source(7, "skipped")],
                   shard={"videos": 8})  # fmt: skip
    assert m.nothing_to_build(shard, copies) == (
        "shard 3 of 4: no videos to build (its 2 were skipped or are copies of others)"
    )


def test_a_new_build_warns_of_skipped_videos_and_marks_copies(tmp_path, capsys):
    out = tmp_path / "DS"
    sources = [source(0), source(1, "skipped", reason="no audio"), source(2, content="h0")]
    manifest = build(sources, settings=NOW)
    started, resumed = m.start_manifest(out, manifest, [0, 1, 2], None)
    assert started is manifest and resumed is False
    assert manifest["sources"][2]["status"] == "duplicate"
    assert manifest["sources"][2]["duplicate_of"] == 0
    err = capsys.readouterr().err
    assert "warning: /v/1.mp4: skipped: no audio" in err
    assert "warning: /v/2.mp4: the same content as /v/0.mp4; built once" in err


def test_a_rerun_continues_the_manifest_on_disk(tmp_path, capsys):
    on_disk = build([source(0, "done", rows=3), source(1)])
    write(tmp_path, "manifest.json", on_disk)
    fresh = build([source(0), source(1)], settings=NOW)
    started, resumed = m.start_manifest(tmp_path, fresh, [0, 1], None)
    assert resumed is True and started == on_disk
    assert capsys.readouterr().err == ""
    other = build([source(0), source(1)], settings={**NOW, "overlap": 0.5})
    with pytest.raises(UserInputError, match="other settings"):
        m.start_manifest(tmp_path, other, [0, 1], None)
    fewer = build([source(0)], settings=NOW)  # A video less than the build on disk.
    with pytest.raises(UserInputError, match=r"other videos \(gone: /v/1.mp4\)"):
        m.start_manifest(tmp_path, fewer, [0], None)


def test_a_new_build_refuses_a_folder_that_holds_something_else(tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(UserInputError) as raised:
        m.start_manifest(tmp_path, build([source(0)]), [0], None)
    assert raised.value.render(flag_of) == (
        f"{tmp_path}: exists, is not empty and holds no build manifest; use a new --out"
    )


def shard_record(index=0, count=2, videos=4, video_list=None):
    record = {"index": index, "count": count, "videos": videos}
    if video_list is not None:
        record["video_list"] = video_list
    return record


VIDEO_LIST = [["/v/0.mp4", 10, 1], ["/v/1.mp4", 20, 2]]


def test_a_rerun_of_a_shard_is_the_same_shard_of_the_same_videos(tmp_path):
    path = tmp_path / "manifest.shard-0-of-2.json"
    now = shard_record(video_list=VIDEO_LIST)
    m.check_same_shard(path, {"shard": shard_record(video_list=VIDEO_LIST)}, now)
    for field, value in (("index", 1), ("count", 3), ("videos", 5)):
        stored = {**shard_record(video_list=VIDEO_LIST), field: value}
        with pytest.raises(UserInputError) as raised:
            m.check_same_shard(path, {"shard": stored}, now)
        shown = {"index": 0, "count": 2, "videos": 4, field: value}
        assert str(raised.value) == f"{path}: was built as {shown}, not {shard_record()}"
    with pytest.raises(UserInputError, match=r"was built as None, not \{'index': 0"):
        m.check_same_shard(path, {}, now)
    with pytest.raises(UserInputError, match=r"was built as \[1\], not"):
        m.check_same_shard(path, {"shard": [1]}, now)
    older = {"shard": shard_record()}  # Written before shards recorded their video list.
    m.check_same_shard(path, older, now)
    assert older["shard"]["video_list"] == VIDEO_LIST
    moved = [VIDEO_LIST[0], ["/v/1.mp4", 21, 2]]
    with pytest.raises(UserInputError) as raised:
        m.check_same_shard(path, {"shard": shard_record(video_list=moved)}, now)
    assert raised.value.render(flag_of) == (
        f"{path}: was built from another video list (/v/1.mp4 has size 21 there, 20 now); use "
        "a new --out, or the videos it was built from"
    )


def refusal_of_shard_0(folder, own: dict) -> str:
    with pytest.raises(UserInputError) as raised:
        m.refuse_other_builds(folder, own, "manifest.shard-0-of-2.json")
    return raised.value.render(flag_of)  # As the command line shows it.


def test_a_shard_refuses_a_folder_of_another_builds_shards(tmp_path):
    own = build([], shard=shard_record(0, 2, video_list=VIDEO_LIST))
    write(tmp_path, "manifest.shard-0-of-2.json", {"not": "read"})  # Its own: not compared.
    m.refuse_other_builds(tmp_path, own, "manifest.shard-0-of-2.json")
    write(tmp_path, "manifest.shard-1-of-2.json", build([], shard=shard_record(1, 2)))
    m.refuse_other_builds(tmp_path, own, "manifest.shard-0-of-2.json")  # One build.
    other = build([], settings={"overlap": 0.5}, shard=shard_record(1, 2))
    write(tmp_path, "manifest.shard-1-of-2.json", other)
    assert refusal_of_shard_0(tmp_path, own) == (
        f"{tmp_path}: holds manifest.shard-1-of-2.json, a shard of another build (settings: "
        "overlap is 0.5 there, 0.75 now); nothing was written; use a new --out, or the same "
        "settings, encoders, videos and shard count"
    )
    for damaged in (
        [1],
        {"settings": {}, "encoders": {}},
        {"shard": {}, "settings": {}, "encoders": []},
        {"shard": {}, "settings": "x", "encoders": {}},
    ):
        write(tmp_path, "manifest.shard-1-of-2.json", damaged)
        assert refusal_of_shard_0(tmp_path, own) == (
            f"{tmp_path / 'manifest.shard-1-of-2.json'}: not a shard manifest of a build; use "
            "a new --out"
        )


def test_a_shard_starts_beside_its_builds_files_only(tmp_path):
    shard = m.Shard(0, 2)
    assert m.may_start_in(tmp_path, None) and m.may_start_in(tmp_path, shard)
    for name in ("shards", "manifest.shard-1-of-2.json", ".lock.shard-1-of-2",
                 ".tmp-write"):  # fmt: skip
        (tmp_path / name).mkdir()
    assert m.may_start_in(tmp_path, shard)
    assert not m.may_start_in(tmp_path, None)  # A single build starts only in an empty one.
    (tmp_path / "manifest.json").write_text("{}")  # An in-place merge's, beside shards.
    assert m.may_start_in(tmp_path, shard)
    (tmp_path / "manifest.shard-1-of-2.json").rmdir()
    assert not m.may_start_in(tmp_path, shard)  # A manifest.json with no shard: another's.
    (tmp_path / "manifest.json").unlink()
    (tmp_path / "other.txt").write_text("x")
    assert not m.may_start_in(tmp_path, shard)


def test_an_empty_build_removes_what_it_wrote_and_nothing_else(tmp_path):
    out = tmp_path / "DS"
    (out / "shards").mkdir(parents=True)
    (out / "manifest.json").write_text("{}")
    (out / ".lock").write_text("")
    m.remove_empty_build(out)
    assert not out.exists()
    (out / "shards").mkdir(parents=True)
    (out / "shards" / "mine.txt").write_text("x")
    (out / "manifest.json").write_text("{}")
    m.remove_empty_build(out)
    assert sorted(p.name for p in out.rglob("*")) == ["mine.txt", "shards"]


def test_the_totals_count_built_rows_and_encoder_calls_per_window():
    manifest = build([
        source(0, "done", rows=3, frames_encoded=16),
        source(1, "done", rows=4, frames_encoded=8),
        source(2, "pending", rows=100, frames_encoded=100),
        source(3, "done", rows=2),  # Built before the calls were counted.
    ])  # fmt: skip
    m.update_totals(manifest)
    assert manifest["rows"] == 9
    assert manifest["frames_encoded_per_window"] == 2.667  # 24 / 9, to 3 places.
    empty = build([source(0, "skipped")])
    m.update_totals(empty)
    assert (empty["rows"], empty["frames_encoded_per_window"]) == (0, 0.0)


def test_a_shard_continues_its_own_manifest_and_refuses_what_is_not_its_build(tmp_path):
    record = shard_record(1, 2, video_list=VIDEO_LIST)
    on_disk = build([source(1, "done", rows=3), source(3)], settings=NOW, shard=record)
    write(tmp_path, "manifest.shard-1-of-2.json", on_disk)
    (tmp_path / "shards").mkdir()
    fresh = build([source(1), source(3)], settings=NOW, shard=record)
    started, resumed = m.start_manifest(tmp_path, fresh, [1, 3], m.Shard(1, 2))
    assert resumed is True and started == on_disk  # Read with the shard's own episodes.
    other_list = [VIDEO_LIST[0], ["/v/9.mp4", 20, 2]]
    moved = build([source(1), source(3)], settings=NOW, shard={**record, "video_list": other_list})
    with pytest.raises(UserInputError) as raised:
        m.start_manifest(tmp_path, moved, [1, 3], m.Shard(1, 2))
    assert str(raised.value).startswith(
        f"{tmp_path / 'manifest.shard-1-of-2.json'}: was built from another video list"
    )
    with pytest.raises(UserInputError, match=f"^{tmp_path}: was built with other settings"):
        m.start_manifest(tmp_path, {**fresh, "settings": {**NOW, "overlap": 0.5}}, [1, 3],
                         m.Shard(1, 2))  # fmt: skip


def test_a_new_shard_starts_beside_its_builds_shards_but_not_beside_anothers(tmp_path):
    record = shard_record(0, 2, video_list=VIDEO_LIST)
    sibling = build([source(1)], settings=NOW, shard=shard_record(1, 2, video_list=VIDEO_LIST))
    write(tmp_path, "manifest.shard-1-of-2.json", sibling)
    fresh = build([source(0)], settings=NOW, shard=record)
    started, resumed = m.start_manifest(tmp_path, fresh, [0], m.Shard(0, 2))
    assert started is fresh and resumed is False
    with pytest.raises(UserInputError, match="exists, is not empty and holds no build manifest"):
        m.start_manifest(tmp_path, build([source(0)], settings=NOW), [0], None)
    foreign = build([source(0)], settings={**NOW, "overlap": 0.5}, shard=record)
    with pytest.raises(UserInputError) as raised:
        m.start_manifest(tmp_path, foreign, [0], m.Shard(0, 2))
    assert str(raised.value).startswith(
        f"{tmp_path}: holds manifest.shard-1-of-2.json, a shard of another build (settings: "
        "overlap is 0.75 there, 0.5 now)"
    )


def test_one_row_of_sixteen_encoder_calls_is_sixteen_a_window():
    manifest = build([source(0, "done", rows=1, frames_encoded=16)])
    m.update_totals(manifest)
    assert manifest["frames_encoded_per_window"] == 16.0


def test_the_shard_check_shows_its_progress_in_a_log_and_leaves_no_bar_on_a_terminal(
    tmp_path, capsys, monkeypatch
):
    import io
    import sys

    write_rows(tmp_path, 0, 3)
    write_rows(tmp_path, 1, 2)
    finished = [source(0, "done", rows=3), source(1, "done", rows=2)]
    m.verify_finished(build(finished), tmp_path)
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(", ")[0] for line in lines][
        -1
    ] == "build-dataset: checking shards: 2/2 shard"
    m.verify_finished(build([source(0, "skipped", reason="x")]), tmp_path)
    assert capsys.readouterr().err == ""  # Nothing to check: no bar at all.

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    terminal = Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    m.verify_finished(build(finished), tmp_path)
    drawn = terminal.getvalue()
    assert "checking shards" in drawn
    assert not drawn.rsplit("\r", 1)[-1].strip()  # The bar is wiped once done.
    terminal.truncate(0)
    m.verify_finished(build([source(0, "skipped", reason="x")]), tmp_path)
    assert terminal.getvalue() == ""
