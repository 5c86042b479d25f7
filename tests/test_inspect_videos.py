"""Which file an inspect strip is read from, on files written by hand (no video is decoded):
the recorded path while it holds the recorded content, else the file of the given folder with
that content, sized before hashed and hashed once; never a file by its name. Milliseconds."""

from pathlib import Path

from jaxclip.fileio import file_digest
from policy_bridge.inspect.videos import (
    ContentIndex,
    FoundVideo,
    RecordedVideo,
    find_recorded_videos,
    numbered_videos,
)


def write(path: Path, content: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content)
    return path


def recorded(path: Path, content: bytes) -> RecordedVideo:
    """What a build records of a video of ``content`` at ``path``: its size and hash."""
    scratch = write(path.parent / ".scratch" / path.name, content)
    entry = RecordedVideo(path, len(content), file_digest(scratch))
    scratch.unlink()
    return entry


def test_videos_are_sized_before_they_are_hashed_and_hashed_once(tmp_path):
    from policy_bridge.inspect.videos import RecordedVideo, find_recorded_videos

    files = {}
    for name, content in {
        "a/one.mkv": b"x" * 10,
        "b/two.mkv": b"y" * 10,
        "c/big.mkv": b"z" * 99,
    }.items():
        files[name] = tmp_path / "root" / name
        files[name].parent.mkdir(parents=True)
        files[name].write_bytes(content)
    hashed = []

    def counting_hash(path):
        hashed.append(Path(path).name)
        return file_digest(path)

    recorded = {
        0: RecordedVideo(tmp_path / "gone" / "one.mkv", 10, file_digest(files["a/one.mkv"])),
        1: RecordedVideo(tmp_path / "gone" / "two.mkv", 10, file_digest(files["b/two.mkv"])),
        2: RecordedVideo(tmp_path / "gone" / "three.mkv", 5, "0" * 32),
        3: RecordedVideo(tmp_path / "gone" / "four.mkv", 10, None),
    }
    found = find_recorded_videos(recorded, [0, 1, 2, 3, 9], tmp_path / "root", counting_hash)
    assert found[0].path == files["a/one.mkv"] and found[1].path == files["b/two.mkv"]
    assert found[2].path is None and found[3].path is None
    assert (
        found[3].problem
        == f"the build recorded no content hash of {tmp_path / 'gone' / 'four.mkv'}"
    )
    assert found[9].problem == "episode 9 names no video"
    assert sorted(hashed) == ["one.mkv", "two.mkv"]  # big.mkv's size never matched.


def test_the_recorded_path_is_taken_while_its_content_is_the_recorded(tmp_path):
    here = write(tmp_path / "v" / "clip1.mkv", b"dig")
    entry = recorded(here, b"dig")
    elsewhere = write(tmp_path / "root" / "copy.mkv", b"dig")
    found = find_recorded_videos({0: entry}, [0, 0], tmp_path / "root")
    assert found == {0: FoundVideo(here)}
    assert found[0].verified and found[0].problem is None
    # Replaced in place, same size: taken from the folder, by content.
    here.write_bytes(b"owl")
    assert find_recorded_videos({0: entry}, [0], tmp_path / "root")[0] == FoundVideo(elsewhere)
    assert find_recorded_videos({0: entry}, [0])[0] == FoundVideo(
        None, f"{here} holds other content than the build read"
    )
    # Gone: said so, with the folder searched when one was given.
    here.unlink()
    elsewhere.unlink()
    assert find_recorded_videos({0: entry}, [0])[0].problem == f"{here} is no longer there"
    write(tmp_path / "root" / "clip1.mkv", b"cat")  # Same name and size, other content.
    assert find_recorded_videos({0: entry}, [0], tmp_path / "root")[0] == FoundVideo(
        None, f"{here} is no longer there, and no video under {tmp_path / 'root'} has its content"
    )


def test_every_episode_asked_for_is_answered(tmp_path):
    kept = write(tmp_path / "v" / "a.mkv", b"kept")
    entries = {
        0: recorded(kept, b"kept"),
        1: recorded(tmp_path / "gone" / "b.mkv", b"moved"),
        9: recorded(tmp_path / "gone" / "c.mkv", b"lost"),
    }
    moved = write(tmp_path / "root" / "b.mkv", b"moved")
    found = find_recorded_videos(entries, [9, 5, 1, 0], tmp_path / "root")
    assert sorted(found) == [0, 1, 5, 9]
    assert (found[0].path, found[1].path, found[5].path, found[9].path) == (kept, moved, None, None)
    assert found[5].problem == "episode 5 names no video"


def test_the_first_file_with_the_content_is_taken_in_search_order(tmp_path):
    entry = recorded(tmp_path / "gone" / "a.mkv", b"same")
    first = write(tmp_path / "root" / "b" / "x.mkv", b"same")
    write(tmp_path / "root" / "c" / "y.mkv", b"same")
    write(tmp_path / "root" / "a" / "z.mkv", b"diff")
    assert find_recorded_videos({3: entry}, [3], tmp_path / "root")[3].path == first


def test_the_index_reads_sizes_once_and_survives_unreadable_files(tmp_path):
    good = write(tmp_path / "one.mkv", b"12345")
    link = tmp_path / "dangling.mkv"
    link.symlink_to(tmp_path / "nowhere.mkv")
    hashed = []

    def failing_hash(path):
        hashed.append(Path(path).name)
        raise OSError("unreadable")

    index = ContentIndex([link, good], failing_hash)
    assert index.size_of(good) == 5 and index.size_of(link) is None
    assert index.size_of(tmp_path) is None  # A folder is no video.
    entry = RecordedVideo(tmp_path / "x.mkv", 5, "00")
    assert index.find(entry) is None and hashed == ["one.mkv"]
    assert index.digest_of(good) is None
    counted = []

    def counting(path):
        counted.append(Path(path).name)
        return "d"

    index = ContentIndex([good], counting)
    assert index.digest_of(good) == "d" and index.digest_of(tmp_path / "one.mkv") == "d"
    assert counted == ["one.mkv"]  # Hashed once, by its real path.
    twin = tmp_path / "twin.mkv"
    twin.symlink_to(good)
    assert index.digest_of(twin) == "d" and counted == ["one.mkv"]
    assert index.holds(good, RecordedVideo(good, 5, "d"))
    assert not index.holds(good, RecordedVideo(good, 4, "d"))
    assert not index.holds(good, RecordedVideo(good, 5, "e"))


def test_numbered_videos_are_unverified_and_missing_ones_said(tmp_path):
    there = write(tmp_path / "a.mkv", b"a")
    gone = tmp_path / "b.mkv"
    found = numbered_videos([there, gone, there], [2, 0, 1, 1])
    assert sorted(found) == [0, 1, 2]
    assert found[0] == FoundVideo(there, None, verified=False)
    assert found[1] == FoundVideo(None, f"{gone} is no longer there", verified=False)
    assert found[2].path == there
