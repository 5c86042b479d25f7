"""The videos of a build, on small files in a temporary folder: the list file, what is
unusable and why, the entries and the duplicate marks. No video is decoded here; the builds
through the CLI cover the same code with real videos."""

import errno
import hashlib
import os

import pytest

from jaxclip.errors import UserInputError
from policy_bridge.dataset.sources import (
    VIDEO_SUFFIXES,
    collect_videos,
    listed_path,
    mark_duplicates,
    source_entry,
    unusable_entry,
)


def touch(path, content=b"x"):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content)
    return path


def test_every_suffix_is_a_video_in_any_case(tmp_path):
    assert VIDEO_SUFFIXES == (".mp4", ".mkv", ".webm", ".mov", ".avi", ".m4v")
    for number, suffix in enumerate(VIDEO_SUFFIXES):
        touch(tmp_path / f"{number}{suffix.upper()}")
    touch(tmp_path / "clip.mp3")
    touch(tmp_path / "mp4")  # The suffix alone is no video's name.
    found = collect_videos(tmp_path).videos
    assert [path.name for path in found] == [
        f"{n}{s.upper()}" for n, s in enumerate(VIDEO_SUFFIXES)
    ]


def test_a_folder_without_videos_names_the_suffixes(tmp_path):
    touch(tmp_path / "notes.txt")
    with pytest.raises(UserInputError) as error:
        collect_videos(tmp_path)
    assert str(error.value) == (f"{tmp_path}: no video files (.mp4, .mkv, .webm, .mov, .avi, .m4v)")


def test_folders_not_searched_are_warned_once_each(tmp_path, capsys):
    root = tmp_path / "videos"
    touch(root / "a.mp4")
    os.symlink(root, root / "up")
    assert collect_videos(root).skipped_folders == [
        {
            "path": str(root / "up"),
            "reason": f"a link back to {root}, a folder it is inside (a loop)",
        }
    ]
    assert capsys.readouterr().err == (
        f"warning: {root / 'up'}: not searched: a link back to {root}, a folder it is inside "
        "(a loop)\n"
    )


def test_an_unreadable_folder_is_listed_with_its_reason(tmp_path, monkeypatch):
    # The suite may run as root, who reads every folder: the refusal is the kernel's.
    root = tmp_path / "videos"
    touch(root / "a.mp4")
    touch(root / "locked" / "b.mp4")
    scandir = os.scandir

    def refusing(folder):
        if str(folder).endswith("locked"):
            raise PermissionError(errno.EACCES, "Permission denied", str(folder))
        return scandir(folder)

    monkeypatch.setattr(os, "scandir", refusing)
    found = collect_videos(root)
    assert found.videos == [root / "a.mp4"]
    assert found.skipped_folders == [
        {"path": str(root / "locked"), "reason": "cannot be read (Permission denied)"}
    ]


def test_a_list_file_skips_blanks_and_comments_and_reads_paths_beside_it(tmp_path):
    absolute = touch(tmp_path / "elsewhere" / "b.mp4")
    touch(tmp_path / "lists" / "a.mkv")
    listing = tmp_path / "lists" / "videos.txt"
    listing.write_text(f"  a.mkv  \n\n   \n# a comment\n  # indented comment\n{absolute}\n")
    found = collect_videos(listing)
    assert found.videos == [tmp_path / "lists" / "a.mkv", absolute]
    assert found.skipped_folders == []


def test_a_list_may_name_a_dangling_link_for_the_build_to_skip(tmp_path):
    os.symlink(tmp_path / "gone.mp4", tmp_path / "dangling.mp4")
    listing = tmp_path / "videos.txt"
    listing.write_text("dangling.mp4\n")
    assert collect_videos(listing).videos == [tmp_path / "dangling.mp4"]


@pytest.mark.parametrize(
    "text, expected",
    [
        ("a.mp4\nmissing.mp4\n", "line 2 names a missing file: missing.mp4"),
        ("# only a comment\n\n", "lists no videos"),
        ("", "lists no videos"),
    ],
)
def test_a_bad_list_is_refused_by_line(tmp_path, text, expected):
    touch(tmp_path / "a.mp4")
    listing = tmp_path / "videos.txt"
    listing.write_text(text)
    with pytest.raises(UserInputError) as error:
        collect_videos(listing)
    assert str(error.value) == f"{listing}: {expected}"


def test_a_binary_list_and_a_missing_source_are_refused(tmp_path):
    binary = touch(tmp_path / "videos.txt", b"\xff\xfe\x00video")
    with pytest.raises(UserInputError) as error:
        collect_videos(binary)
    assert str(error.value) == f"{binary}: not a text list of video paths"
    with pytest.raises(UserInputError) as error:
        collect_videos(tmp_path / "nothing")
    assert str(error.value) == f"{tmp_path / 'nothing'}: no such directory or list file"


def test_unusable_entries_by_kind(tmp_path):
    video = touch(tmp_path / "a.mp4")
    assert unusable_entry(video) is None
    (tmp_path / "dir.mp4").mkdir()
    assert unusable_entry(tmp_path / "dir.mp4") == "a directory, not a video file"
    os.symlink(tmp_path / "gone.mp4", tmp_path / "dangling.mp4")
    assert unusable_entry(tmp_path / "dangling.mp4") == (
        f"a dangling symbolic link (to {tmp_path / 'gone.mp4'})"
    )
    os.symlink(tmp_path / "loop.mp4", tmp_path / "loop.mp4")
    assert unusable_entry(tmp_path / "loop.mp4") == "a symbolic link loop"
    os.mkfifo(tmp_path / "pipe.mp4")
    assert unusable_entry(tmp_path / "pipe.mp4") == "not a regular file"
    assert unusable_entry(tmp_path / "never.mp4") == "cannot be read (No such file or directory)"
    touch(tmp_path / "file")
    assert unusable_entry(tmp_path / "file" / "below.mp4") == "cannot be read (Not a directory)"


def test_an_unreadable_file_is_unusable(tmp_path, monkeypatch):
    video = touch(tmp_path / "a.mp4")
    asked = []
    monkeypatch.setattr(os, "access", lambda path, mode: asked.append((path, mode)) and False)
    assert unusable_entry(video) == "cannot be read (permission denied)"
    assert asked == [(video, os.R_OK)]


def test_listed_path_resolves_links_of_files_only(tmp_path):
    video = touch(tmp_path / "real" / "a.mp4")
    os.symlink(video, tmp_path / "link.mp4")
    os.symlink(tmp_path / "gone.mp4", tmp_path / "dangling.mp4")
    os.chdir(tmp_path)
    assert listed_path(tmp_path / "link.mp4") == str(video)
    assert listed_path(tmp_path / "real" / ".." / "real" / "a.mp4") == str(video)
    # An unusable entry is named as given, made absolute, not resolved through its link.
    assert listed_path(tmp_path / "dangling.mp4") == str(tmp_path / "dangling.mp4")
    assert listed_path(type(tmp_path)("dangling.mp4")) == str(tmp_path / "dangling.mp4")


def test_source_entry_of_a_video_and_of_an_unusable_entry(tmp_path):
    video = touch(tmp_path / "a.mp4", b"twelve bytes")
    assert source_entry(video, 3) == {
        "path": str(video),
        "episode": 3,
        "status": "pending",
        "size": 12,
        "hash": hashlib.blake2b(b"twelve bytes", digest_size=16).hexdigest(),
    }
    (tmp_path / "dir.mp4").mkdir()
    assert source_entry(tmp_path / "dir.mp4", 4) == {
        "path": str(tmp_path / "dir.mp4"),
        "episode": 4,
        "status": "skipped",
        "size": None,
        "hash": None,
        "reason": "a directory, not a video file",
    }


def test_copies_are_marked_after_their_first_and_never_across_statuses(capsys):
    sources = [
        {"path": "/v/skipped.mp4", "episode": 0, "status": "skipped", "hash": "h1"},
        {"path": "/v/a.mp4", "episode": 1, "status": "pending", "hash": "h1"},
        {"path": "/v/b.mp4", "episode": 2, "status": "pending", "hash": "h2"},
        {"path": "/v/a-copy.mp4", "episode": 3, "status": "pending", "hash": "h1"},
        {"path": "/v/done.mp4", "episode": 4, "status": "done", "hash": "h2"},
        {"path": "/v/a-again.mp4", "episode": 5, "status": "pending", "hash": "h1"},
    ]
    mark_duplicates(sources)
    assert [(s["status"], s.get("duplicate_of")) for s in sources] == [
        ("skipped", None),
        ("pending", None),
        ("pending", None),
        ("duplicate", 1),
        ("done", None),
        ("duplicate", 1),
    ]
    assert capsys.readouterr().err == (
        "warning: /v/a-copy.mp4: the same content as /v/a.mp4; built once\n"
        "warning: /v/a-again.mp4: the same content as /v/a.mp4; built once\n"
    )
