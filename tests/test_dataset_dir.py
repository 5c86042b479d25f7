"""Reading a ``DS/`` written by hand: the manifest's field checks, the shard checks, the
content groups a split keeps together, and the concatenation in episode order."""

import json

import numpy as np
import pytest

from experiments.cli.arguments import flag_of
from jaxclip.data.dataset_dir import (
    content_groups,
    is_dataset_dir,
    load_dataset_dir,
    read_manifest,
    shard_manifest_name,
    shard_path,
    shard_problem,
)
from jaxclip.data.row_shards import RowShards
from jaxclip.errors import UserInputError


def done(episode, rows, content="h"):
    return {
        "path": f"/v/{episode}.mp4",
        "episode": episode,
        "status": "done",
        "rows": rows,
        "hash": f"{content}{episode}",
    }


def write_manifest(folder, sources, name="manifest.json", **fields):
    folder.mkdir(parents=True, exist_ok=True)
    manifest = {"settings": {}, "encoders": {}, "sources": sources, **fields}
    (folder / name).write_text(json.dumps(manifest))


def write_shard(folder, episode, rows, first=0.0, **arrays):
    path = shard_path(folder, episode)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = {
        "audio": np.full((rows, 3), episode, np.float32),
        "video": np.arange(rows * 2, dtype=np.float32).reshape(rows, 2) + 100 * episode,
        "episode": np.full(rows, episode, np.int64),
        "start_s": first + 0.5 * np.arange(rows),
        **arrays,
    }
    np.savez(path, **columns)
    return path


def test_names_of_a_ds(tmp_path):
    assert shard_path(tmp_path, 7) == tmp_path / "shards" / "00007.npz"
    assert shard_path(tmp_path, 123456) == tmp_path / "shards" / "123456.npz"
    assert shard_manifest_name(2, 5) == "manifest.shard-2-of-5.json"
    assert not is_dataset_dir(tmp_path)
    (tmp_path / "manifest.json").mkdir()
    assert not is_dataset_dir(tmp_path)  # A folder of that name is no manifest.
    assert not is_dataset_dir(tmp_path / "manifest.json" / "x")
    ds = tmp_path / "ds"
    write_manifest(ds, [])
    assert is_dataset_dir(ds)
    (tmp_path / "file").write_text("")
    assert not is_dataset_dir(tmp_path / "file")


def test_a_valid_manifest_is_returned_whole(tmp_path):
    sources = [
        done(0, 3),
        {"path": "/v/1.mp4", "episode": 1, "status": "skipped", "hash": None, "reason": "r"},
        {"path": "/v/2.mp4", "episode": 2, "status": "duplicate", "hash": "h0", "duplicate_of": 0},
        {"path": "/v/3.mp4", "episode": 3, "status": "pending", "hash": "h3"},
    ]
    write_manifest(tmp_path, sources, extra=1)
    assert read_manifest(tmp_path) == {
        "settings": {},
        "encoders": {},
        "sources": sources,
        "extra": 1,
    }


def test_a_shard_manifest_has_its_own_episodes(tmp_path):
    write_manifest(tmp_path, [done(1, 2), done(4, 2)], name="manifest.shard-1-of-3.json")
    manifest = read_manifest(tmp_path, "manifest.shard-1-of-3.json", episodes=[1, 4])
    assert [source["episode"] for source in manifest["sources"]] == [1, 4]
    with pytest.raises(UserInputError, match=r"sources\[0\] is numbered episode 1;"):
        read_manifest(tmp_path, "manifest.shard-1-of-3.json")
    # A rerun with fewer videos: its sources past them are read as they are, for the
    # comparison of videos to name; those it has are still numbered as they must be.
    fewer = read_manifest(tmp_path, "manifest.shard-1-of-3.json", episodes=[1])
    assert [source["episode"] for source in fewer["sources"]] == [1, 4]
    with pytest.raises(UserInputError, match=r"sources\[0\] is numbered episode 1;"):
        read_manifest(tmp_path, "manifest.shard-1-of-3.json", episodes=[0])
    rowless = {k: v for k, v in done(4, 2).items() if k != "rows"}
    write_manifest(tmp_path, [done(1, 2), rowless], name="m.json")
    with pytest.raises(UserInputError, match=r"sources\[1\] has no 'rows' field"):
        read_manifest(tmp_path, "m.json", episodes=[1])


DAMAGED = [
    ({"settings": [], "encoders": {}}, "its 'settings' field is missing or not an object"),
    ({"encoders": None}, "its 'encoders' field is missing or not an object"),
    ({"sources": ["x"]}, "sources[0] is not an object"),
    (
        {"sources": [{**done(0, 1), "status": "finished"}]},
        "sources[0] has status 'finished', not one of ('done', 'skipped', 'duplicate', 'pending')",
    ),
    (
        {"sources": [{"episode": 0, "status": "done", "rows": 1, "hash": "h"}]},
        "sources[0] has no 'path' field",
    ),
    ({"sources": [{**done(0, 1), "hash": None}]}, "sources[0] 'hash' is NoneType, not str"),
    ({"sources": [{**done(0, 1), "rows": True}]}, "sources[0] 'rows' is bool, not int"),
    ({"sources": [{**done(0, 1), "rows": 1.0}]}, "sources[0] 'rows' is float, not int"),
    ({"sources": [{**done(0, 1), "episode": "0"}]}, "sources[0] 'episode' is str, not int"),
    (
        {"sources": [{"path": "/v", "episode": 0, "status": "pending", "hash": 5}]},
        "sources[0] 'hash' is int, not str or NoneType",
    ),
    (
        {"sources": [{"path": "/v", "episode": 0, "status": "duplicate", "hash": "h"}]},
        "sources[0] has no 'duplicate_of' field",
    ),
    ({"sources": [done(0, 1), done(2, 1)]}, "sources[1] is numbered episode 2"),
]


@pytest.mark.parametrize("fields, what", DAMAGED)
def test_a_damaged_manifest_names_the_field(tmp_path, fields, what):
    manifest = {"settings": {}, "encoders": {}, "sources": [], **fields}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(UserInputError) as error:
        read_manifest(tmp_path)
    assert error.value.fields == ("out",)
    assert error.value.render(flag_of) == (
        f"{tmp_path / 'manifest.json'}: damaged manifest: {what}; "
        "build the videos again into a new --out"
    )


@pytest.mark.parametrize("content", ['{"settings": {}}', "[1, 2]", '{"sources": {}}'])
def test_json_without_a_list_of_sources_is_no_manifest(tmp_path, content):
    (tmp_path / "manifest.json").write_text(content)
    with pytest.raises(UserInputError) as error:
        read_manifest(tmp_path)
    assert str(error.value) == (
        f"{tmp_path / 'manifest.json'}: not a build-dataset manifest (no list of sources)"
    )


def test_shard_problems_by_kind(tmp_path):
    source = done(0, 3)
    assert shard_problem(tmp_path, source) == "its shard is missing"
    path = write_shard(tmp_path, 0, 3)
    assert shard_problem(tmp_path, source) is None
    assert shard_problem(tmp_path, {**source, "rows": 4}) == (
        "its shard holds 3 rows, the manifest says 4"
    )
    write_shard(tmp_path, 0, 3, start_s=np.zeros(2))
    assert shard_problem(tmp_path, source) == (
        "its arrays disagree in length (audio 3, episode 3, start_s 2, video 3)"
    )
    data = bytearray(write_shard(tmp_path, 0, 3).read_bytes())
    data[200] ^= 0xFF  # Inside the first member's bytes: its CRC no longer holds.
    path.write_bytes(bytes(data))
    assert "CRC" in shard_problem(tmp_path, source) or "corrupt" in shard_problem(tmp_path, source)
    assert not shard_problem(tmp_path, source).startswith(str(path))  # The path is the caller's.
    path.write_bytes(b"PK\x03\x04 truncated")
    assert shard_problem(tmp_path, source).startswith("corrupt or truncated .npz")


def test_content_groups_join_copies_to_their_first(tmp_path):
    manifest = {
        "sources": [
            {"episode": 0, "hash": "a"},
            {"episode": 1, "hash": "b"},
            {"episode": 2, "hash": "a"},
            {"episode": 3, "hash": None},  # Unreadable: no content, a group of its own.
            {"episode": 4, "hash": None},
            {"episode": 5, "hash": "b"},
        ]
    }
    assert content_groups(manifest) == {0: 0, 1: 1, 2: 0, 3: 3, 4: 4, 5: 1}


@pytest.mark.parametrize("mapped", [False, True])
def test_finished_shards_are_joined_in_episode_order(tmp_path, mapped):
    sources = [
        done(0, 2),
        {"path": "/v/1.mp4", "episode": 1, "status": "skipped", "hash": None},
        done(2, 3),
    ]
    write_manifest(tmp_path, sources)
    write_shard(tmp_path, 0, 2, task=np.array([4, 4]))
    write_shard(tmp_path, 1, 1)  # A leftover of a skipped source is never read.
    write_shard(tmp_path, 2, 3, first=10.0)
    arrays = load_dataset_dir(tmp_path, mapped=mapped) if mapped else load_dataset_dir(tmp_path)
    assert sorted(arrays) == ["audio", "episode", "start_s", "video"]  # ``task``: not in all.
    assert all(isinstance(a, RowShards) == mapped for a in arrays.values())
    # Mapped: each shard's pages are read when used; else every shard is read whole.
    parts = arrays["video"].parts if mapped else [arrays["video"]]
    assert all(isinstance(part, np.memmap) == mapped for part in parts)
    np.testing.assert_array_equal(np.asarray(arrays["episode"]), [0, 0, 2, 2, 2])
    np.testing.assert_array_equal(np.asarray(arrays["start_s"]), [0.0, 0.5, 10.0, 10.5, 11.0])
    np.testing.assert_array_equal(np.asarray(arrays["video"])[2], [200.0, 201.0])
    np.testing.assert_array_equal(np.asarray(arrays["audio"])[:, 0], [0, 0, 2, 2, 2])


def test_a_ds_without_a_finished_video_is_refused(tmp_path):
    write_manifest(tmp_path, [{"path": "/v/0.mp4", "episode": 0, "status": "pending", "hash": "h"}])
    with pytest.raises(UserInputError) as error:
        load_dataset_dir(tmp_path)
    assert str(error.value) == f"{tmp_path}: the dataset has no finished video yet"
