"""``build-dataset --merge`` over shard builds written by hand: the joined manifest worked out
from how the shards were written, every refusal by its line, and how shard files are placed.
The CLI builds of tests/test_dataset_scale.py merge real builds; these run in milliseconds."""

import json
import os

import numpy as np
import pytest

from experiments.cli.arguments import flag_of
from jaxclip import __version__
from jaxclip.data.dataset_dir import shard_path
from jaxclip.errors import UserInputError
from policy_bridge.dataset import merge
from policy_bridge.dataset.merge import joined_manifest, merge_datasets, shard_manifests

SETTINGS = {"overlap": 0.5}
ENCODERS = {"ast": {"hash": "a"}}


def video(episode, content=None):
    """A source as a shard lists it when built, and its video-list record."""
    content = content or f"h{episode}"
    source = {
        "path": f"/v/{episode}.mp4",
        "episode": episode,
        "status": "done",
        "size": 10 + episode,
        "hash": content,
        "rows": episode + 1,
        "frames_encoded": 2 * (episode + 1),
    }
    return source, [source["path"], source["size"], 1000 + episode]


def write_build(root, count, videos=5, contents=None, change=None):
    """``count`` shard DS/s of one build of ``videos`` videos under ``root``: shard I holds
    every count-th episode from I. ``change(index, manifest)`` edits a manifest first."""
    contents = contents or {}
    built = [video(e, contents.get(e)) for e in range(videos)]
    video_list = [record for _, record in built]
    folders = []
    for index in range(count):
        folder = root / f"shard{index}"
        sources = [dict(source) for source, _ in built[index::count]]
        manifest = {
            "settings": dict(SETTINGS),
            "encoders": dict(ENCODERS),
            "sources": sources,
            "shard": {"index": index, "count": count, "videos": videos, "video_list": video_list},
        }
        if change:
            change(index, manifest)
        folder.mkdir(parents=True)
        (folder / f"manifest.shard-{index}-of-{count}.json").write_text(json.dumps(manifest))
        for source in manifest["sources"]:
            if source["status"] == "done":
                write_shard(folder, source["episode"], source["rows"])
        folders.append(folder)
    return folders


def write_shard(folder, episode, rows):
    path = shard_path(folder, episode)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        audio=np.full((rows, 2), episode, np.float32),
        video=np.full((rows, 3), episode, np.float32),
        episode=np.full(rows, episode),
        start_s=np.arange(rows) * 0.5,
    )


def refusal(call):
    with pytest.raises(UserInputError) as error:
        call()
    return error.value.render(flag_of)  # As the command line shows it.


def test_shards_join_in_episode_order_into_the_one_process_manifest(tmp_path):
    folders = write_build(tmp_path, 2, videos=5)
    manifest, holder = joined_manifest(shard_manifests(folders))
    sources = [video(e)[0] for e in range(5)]
    rows = 1 + 2 + 3 + 4 + 5
    assert manifest == {
        "tool": "steve-audio",
        "version": __version__,
        "settings": SETTINGS,
        "encoders": ENCODERS,
        "sources": sources,
        "rows": rows,
        "frames_encoded_per_window": 2.0,
    }
    assert holder == {0: folders[0], 1: folders[1], 2: folders[0], 3: folders[1], 4: folders[0]}


def test_frames_per_window_is_rounded_to_three_places_and_folders_are_kept(tmp_path):
    skipped = [{"path": "/v/loop", "reason": "a loop"}]

    def change(index, manifest):
        manifest["skipped_folders"] = skipped
        for source in manifest["sources"]:
            source["frames_encoded"] = 1 if source["episode"] == 0 else 0

    folders = write_build(tmp_path, 3, videos=3, change=change)
    manifest, _ = joined_manifest(shard_manifests(folders))
    assert manifest["rows"] == 6
    assert manifest["frames_encoded_per_window"] == 0.167  # 1 / 6
    assert manifest["skipped_folders"] == skipped


def test_a_copy_in_a_later_shard_is_the_first_ones_duplicate_without_its_rows(tmp_path, capsys):
    # Episodes 1 (shard 1) and 2 (shard 0) hold episode 0's content; 2 was found a copy by
    # its own shard already. Episode 3 was never readable: no hash, kept as it is.
    def change(index, manifest):
        for source in manifest["sources"]:
            if source["episode"] == 2:
                source.update(status="duplicate", duplicate_of=0)
                del source["rows"], source["frames_encoded"]
            if source["episode"] == 3:
                source.update(status="skipped", hash=None, reason="a directory")
                del source["rows"], source["frames_encoded"]

    folders = write_build(tmp_path, 2, videos=4, contents={1: "h0", 2: "h0"}, change=change)
    manifest, _ = joined_manifest(shard_manifests(folders))
    listed = [(s["episode"], s["status"], s.get("duplicate_of")) for s in manifest["sources"]]
    assert listed == [
        (0, "done", None),
        (1, "duplicate", 0),
        (2, "duplicate", 0),
        (3, "skipped", None),
    ]
    assert manifest["sources"][1] == {
        "path": "/v/1.mp4",
        "episode": 1,
        "status": "duplicate",
        "size": 11,
        "hash": "h0",
        "duplicate_of": 0,
    }
    assert manifest["rows"] == 1
    assert capsys.readouterr().err == (
        "warning: /v/1.mp4: the same content as episode 0; its rows are left out\n"
    )


def test_inputs_that_are_no_shard_builds_are_refused(tmp_path):
    assert refusal(lambda: shard_manifests([tmp_path / "none"])) == (
        f"{tmp_path / 'none'}: no such directory"
    )
    (tmp_path / "empty").mkdir()
    assert refusal(lambda: shard_manifests([tmp_path / "empty"])) == (
        f"{tmp_path / 'empty'}: holds no shard manifest (manifest.shard-*-of-*.json)"
    )


@pytest.mark.parametrize(
    "shard",
    [
        None,
        [],
        {"index": 0, "count": 2},
        {"index": -1, "count": 2, "videos": 2},
        {"index": 0, "count": 2, "videos": -1},
        {"index": 2, "count": 2, "videos": 2},
        {"index": True, "count": 2, "videos": 2},
        {"index": 0, "count": 2.0, "videos": 2},
    ],
)
def test_a_shard_record_that_is_not_valid_is_refused(tmp_path, shard):
    folder = tmp_path / "ds"
    folder.mkdir()
    name = "manifest.shard-0-of-2.json"
    (folder / name).write_text(json.dumps({"sources": [], "shard": shard}))
    assert refusal(lambda: shard_manifests([folder])) == (
        f"{folder / name}: has no valid 'shard' record of its build"
    )


def test_a_json_list_is_no_shard_manifest(tmp_path):
    (tmp_path / "manifest.shard-0-of-1.json").write_text("[]")
    assert refusal(lambda: shard_manifests([tmp_path])).endswith(
        "has no valid 'shard' record of its build"
    )


def test_the_last_shard_of_a_count_is_valid(tmp_path):
    folders = write_build(tmp_path, 3, videos=2)  # Shard 2 of 3 holds no video.
    found = shard_manifests(folders)
    assert sorted(found) == [0, 1, 2]
    assert found[2] == (folders[2], json.loads(next(folders[2].glob("*.json")).read_text()))


def test_a_shard_named_twice_is_refused(tmp_path):
    folders = write_build(tmp_path, 2)
    (tmp_path / "again").mkdir()
    name = "manifest.shard-1-of-2.json"
    (tmp_path / "again" / name).write_bytes((folders[1] / name).read_bytes())
    assert refusal(lambda: shard_manifests([*folders, tmp_path / "again"])) == (
        f"{tmp_path / 'again' / name}: shard 1 is also in {folders[1]}"
    )


def test_the_video_list_is_checked_against_the_shards_entries(tmp_path):
    def no_list(index, manifest):
        del manifest["shard"]["video_list"]

    folders = write_build(tmp_path / "a", 2, change=no_list)
    assert refusal(lambda: shard_manifests(folders)) == (
        f"{folders[0] / 'manifest.shard-0-of-2.json'}: records no video list (an earlier "
        "version wrote it); rerun its build-dataset command, which records it"
    )

    def short_list(index, manifest):
        manifest["shard"]["video_list"] = manifest["shard"]["video_list"][:-1]

    folders = write_build(tmp_path / "b", 2, change=short_list)
    assert refusal(lambda: shard_manifests(folders)) == (
        f"{folders[0] / 'manifest.shard-0-of-2.json'}: damaged manifest: its video list is "
        "not of its videos"
    )

    def other_size(index, manifest):
        if index == 1:
            manifest["shard"]["video_list"][3] = ["/v/3.mp4", 99, 1003]

    folders = write_build(tmp_path / "c", 2, change=other_size)
    assert refusal(lambda: shard_manifests(folders)) == (
        f"{folders[1] / 'manifest.shard-1-of-2.json'}: damaged manifest: episode 3 is "
        "/v/3.mp4, its video list says ['/v/3.mp4', 99, 1003]"
    )

    def not_a_record(index, manifest):
        manifest["shard"]["video_list"][0] = "/v/0.mp4"

    folders = write_build(tmp_path / "d", 2, change=not_a_record)
    assert "episode 0 is /v/0.mp4, its video list says /v/0.mp4" in refusal(
        lambda: shard_manifests(folders)
    )


def test_shards_of_another_build_unfinished_or_missing_are_refused(tmp_path):
    def other_settings(index, manifest):
        if index == 2:
            manifest["settings"] = {"overlap": 0.75}

    folders = write_build(tmp_path / "a", 3, change=other_settings)
    assert refusal(lambda: joined_manifest(shard_manifests(folders))) == (
        f"{folders[2] / 'manifest.shard-2-of-3.json'}: belongs to another build than "
        f"{folders[0] / 'manifest.shard-0-of-3.json'} (settings: overlap is 0.75 here, 0.5 in "
        "shard 0)"
    )

    def pending(index, manifest):
        if index == 1:
            for source in manifest["sources"]:
                source["status"] = "pending"

    folders = write_build(tmp_path / "b", 2, change=pending)
    assert refusal(lambda: joined_manifest(shard_manifests(folders))) == (
        f"{folders[1] / 'manifest.shard-1-of-2.json'}: shard 1 is unfinished (2 videos to go, "
        "first /v/1.mp4); rerun its build-dataset command"
    )
    folders = write_build(tmp_path / "c", 4, videos=8)
    assert refusal(lambda: joined_manifest(shard_manifests([folders[1], folders[2]]))) == (
        "shards 0, 3 of 4 are missing; build them, or name the DS/ that holds them"
    )


def test_the_first_shard_found_is_the_one_compared_against(tmp_path):
    def other_encoders(index, manifest):
        if index == 0:
            manifest["encoders"] = {"ast": {"hash": "b"}}

    folders = write_build(tmp_path, 2, change=other_encoders)
    assert refusal(lambda: joined_manifest(shard_manifests([folders[1], folders[0]]))) == (
        f"{folders[0] / 'manifest.shard-0-of-2.json'}: belongs to another build than "
        f"{folders[1] / 'manifest.shard-1-of-2.json'} (encoders: ast.hash is 'b' here, 'a' in "
        "shard 1)"
    )


def test_a_merge_into_a_new_out_links_every_shard_file(tmp_path):
    folders = write_build(tmp_path, 2, videos=3)
    out = tmp_path / "out"
    manifest = merge_datasets(folders, out)
    assert json.loads((out / "manifest.json").read_text()) == manifest
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "shards"]  # Made whole.
    assert sorted(p.name for p in (out / "shards").iterdir()) == [
        "00000.npz",
        "00001.npz",
        "00002.npz",
    ]
    for episode, folder in enumerate([folders[0], folders[1], folders[0]]):
        assert os.path.samefile(shard_path(out, episode), shard_path(folder, episode))
    assert merge_datasets(folders, out) == manifest  # Again: every file already there.


def test_a_shard_file_is_copied_where_it_cannot_be_linked(tmp_path, monkeypatch):
    folders = write_build(tmp_path, 1, videos=2)

    def no_links(source, target):
        raise OSError(18, "Invalid cross-device link")

    monkeypatch.setattr(os, "link", no_links)
    out = tmp_path / "out"
    merge_datasets(folders, out)
    for episode in range(2):
        copy, original = shard_path(out, episode), shard_path(folders[0], episode)
        assert not os.path.samefile(copy, original)
        assert copy.read_bytes() == original.read_bytes()


def test_a_new_out_another_process_makes_meanwhile_is_left_to_it(tmp_path, monkeypatch):
    folders = write_build(tmp_path, 1, videos=2)
    out, link = tmp_path / "out", os.link

    def racing_link(source, target):  # Another process fills OUT while the shards are placed.
        out.mkdir(exist_ok=True)
        (out / "theirs").write_text("x")
        link(source, target)

    monkeypatch.setattr(os, "link", racing_link)
    with pytest.raises(UserInputError) as refused:
        merge_datasets(folders, out)
    assert refused.value.render(flag_of) == (
        f"{out}: another process created it meanwhile; use a new --out"
    )
    assert refused.value.__suppress_context__
    assert [p.name for p in out.iterdir()] == ["theirs"]  # Theirs, as they made it.
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted([*(f.name for f in folders), "out"])  # No staging folder beside it.


def test_a_merge_in_place_writes_only_the_joined_manifest(tmp_path):
    folders = write_build(tmp_path, 1, videos=2)
    before = sorted(p.name for p in folders[0].rglob("*"))
    manifest = merge_datasets(folders, folders[0])
    assert sorted(p.name for p in folders[0].rglob("*")) == sorted(
        [*before, ".lock", "manifest.json"]
    )
    assert json.loads((folders[0] / "manifest.json").read_text()) == manifest


def test_what_the_merge_refuses_to_write(tmp_path):
    folders = write_build(tmp_path, 2, videos=2)
    (tmp_path / "file").write_text("")
    assert refusal(lambda: merge_datasets(folders, tmp_path / "file")) == (
        f"{tmp_path / 'file'}: exists and is not a directory; use a new --out"
    )
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("")
    assert refusal(lambda: merge_datasets(folders, tmp_path / "busy")) == (
        f"{tmp_path / 'busy'}: is not empty and holds files the merge does not write (such as "
        "notes.txt); use a new --out"
    )
    # Shard manifests are the input's own files only: a new --out holding one is refused.
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "manifest.shard-0-of-2.json").write_text("{}")
    assert "such as manifest.shard-0-of-2.json" in refusal(
        lambda: merge_datasets(folders, tmp_path / "other")
    )
    (tmp_path / "merged").mkdir()
    (tmp_path / "merged" / "manifest.json").write_text(json.dumps({"sources": []}))
    assert refusal(lambda: merge_datasets(folders, tmp_path / "merged")) == (
        f"{tmp_path / 'merged'}: already holds another build's manifest.json"
    )
    assert not (tmp_path / "merged" / "shards").exists()


def test_a_build_without_rows_or_with_a_damaged_shard_file_is_refused(tmp_path):
    def all_skipped(index, manifest):
        for source in manifest["sources"]:
            source.update(status="skipped")

    folders = write_build(tmp_path / "a", 2, videos=2, change=all_skipped)
    assert refusal(lambda: merge_datasets(folders, tmp_path / "out")) == (
        "no video of any shard gave a window; nothing to merge"
    )
    folders = write_build(tmp_path / "b", 2, videos=4)
    write_shard(folders[1], 3, 2)  # The manifest says 4 rows.
    assert refusal(lambda: merge_datasets(folders, tmp_path / "out")) == (
        "/v/3.mp4: its shard holds 2 rows, the manifest says 4; rerun the shard that built it"
    )
    assert not (tmp_path / "out").exists()


def test_the_names_of_shard_manifests_and_files(tmp_path):
    assert (
        merge.manifest_name({"shard": {"index": 3, "count": 12}}) == "manifest.shard-3-of-12.json"
    )
    for name in ("00000.npz", "123456.npz", ".00001.npz.abc.tmp", ".anything"):
        assert merge.SHARD_NAME.fullmatch(name)
    for name in ("0001.npz", "00001.npy", "x00001.npz", "00001.npz.bak"):
        assert not merge.SHARD_NAME.fullmatch(name)


def test_sources_without_a_hash_or_a_frame_count_are_kept_in_place(tmp_path):
    # Episode 0 was never readable (no hash): every later episode is still joined. No source
    # records frames_encoded (manifests written before it): 0 frames a window.
    def change(index, manifest):
        for source in manifest["sources"]:
            del source["frames_encoded"]
            if source["episode"] == 0:
                source.update(status="skipped", hash=None, reason="a dangling symbolic link")
                del source["rows"]

    folders = write_build(tmp_path, 2, videos=4, change=change)
    manifest, _ = joined_manifest(shard_manifests(folders))
    assert [(s["episode"], s["status"]) for s in manifest["sources"]] == [
        (0, "skipped"),
        (1, "done"),
        (2, "done"),
        (3, "done"),
    ]
    assert manifest["rows"] == 2 + 3 + 4
    assert manifest["frames_encoded_per_window"] == 0.0


def test_one_row_gives_its_own_frame_count(tmp_path):
    folders = write_build(tmp_path, 1, videos=1)  # Episode 0: 1 row, 2 frames encoded.
    manifest, _ = joined_manifest(shard_manifests(folders))
    assert (manifest["rows"], manifest["frames_encoded_per_window"]) == (1, 2.0)


def test_a_new_out_may_be_deep_and_only_merge_files_may_sit_in_it(tmp_path):
    folders = write_build(tmp_path, 1, videos=1)
    deep = tmp_path / "new" / "deeper" / "out"
    merge_datasets(folders, deep)
    assert shard_path(deep, 0).is_file()
    for name in ("notes", "zzz.txt"):  # An empty folder; a file sorted after shards/.
        out = tmp_path / f"out-{name}"
        (out / "shards").mkdir(parents=True)
        (out / name).mkdir() if name == "notes" else (out / name).write_text("")
        assert merge.foreign_entry(out, is_input=False) == name
