"""What makes two manifests one build, in pure functions: the settings, the encoders, the
shard count and the video list. A rerun, a shard beside other shards and the merge all
compare through here, and each refusal names the first difference."""

from jaxclip.fileio import first_difference

# Manifests written before a setting existed were built as this value of it says.
# held_frame_seconds: before held frames, every gap longer than a frame period was a hole,
# which is what 0 gives.
SETTINGS_ADDED_SINCE = {"encoder_precision": "float32", "held_frame_seconds": 0.0}


def stored_settings(manifest: dict) -> dict:
    """A manifest's settings, with the values of those added since it was written."""
    stored = manifest.get("settings")
    return {**SETTINGS_ADDED_SINCE, **stored} if isinstance(stored, dict) else stored


# How a refusal names the two sides it compares: what is on disk, and this run.
THERE_NOW = ("there", "now")


def difference_detail(there, now, labels=THERE_NOW) -> str | None:
    """The first key where two JSON values differ, with both values ("overlap is 0.5 there,
    0.75 now"), or None when they are equal."""
    found = first_difference(there, now)
    if found is None:
        return None
    key, a, b = found
    return f"{key} is {a!r} {labels[0]}, {b!r} {labels[1]}"


VIDEO_FIELDS = ("path", "size", "mtime_ns")


def video_list_difference(there: list, now: list, labels=THERE_NOW) -> str | None:
    """The first video where two lists of ``video_identity`` records differ, or None when
    they are the same list."""
    one, other = labels
    for episode, (a, b) in enumerate(zip(there, now, strict=False)):
        if a[0] != b[0]:
            return f"episode {episode} is {a[0]} {one}, {b[0]} {other}"
        for field, x, y in zip(VIDEO_FIELDS[1:], a[1:], b[1:], strict=True):
            if x != y:
                return f"{a[0]} has {field} {x} {one}, {y} {other}"
    if len(there) != len(now):
        return f"{len(there)} videos {one}, {len(now)} {other}"
    return None


def build_difference(there: dict, now: dict, labels=THERE_NOW) -> str | None:
    """Why two shard manifests are not of one build: the first difference of their shard
    count, settings, encoders and video list, in that order; None when they are one build.
    A manifest without a video list (written before shards recorded one) is compared on the
    rest."""
    count_there, count_now = there["shard"]["count"], now["shard"]["count"]
    if count_there != count_now:
        return f"{count_there} shards {labels[0]}, {count_now} {labels[1]}"
    for what, a, b in (
        ("settings", stored_settings(there), stored_settings(now)),
        ("encoders", there["encoders"], now["encoders"]),
    ):
        detail = difference_detail(a, b, labels)
        if detail:
            return f"{what}: {detail}"
    lists = there["shard"].get("video_list"), now["shard"].get("video_list")
    if None in lists:
        return None
    detail = video_list_difference(*lists, labels)
    return f"videos: {detail}" if detail else None
