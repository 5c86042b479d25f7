"""Per-episode recordings: an mp4 (OpenCV, 20 fps, 256x160) and an MCAP file for Foxglove.

MCAP channels (JSON encoding): ``/camera`` frames as ``foxglove.CompressedImage`` JPEGs,
``/action`` the agent's actions, ``/inventory`` the inventory, ``/goal`` the goal embedding.
Both files are written beside their final names and renamed only when the episode ends.
"""

import base64
import contextlib
import json

import cv2
import numpy as np

from jaxclip.fileio import atomic_path

FPS = 20
VIDEO_SIZE = (256, 160)  # (width, height), as the paper's rollout videos.
STEP_NS = 1_000_000_000 // FPS

COMPRESSED_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}
JSON_OBJECT_SCHEMA = {"type": "object"}


def to_jsonable(value):
    """Actions and inventories hold numpy values; JSON wants plain numbers and lists."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    return value


class EpisodeRecorder:
    """Context manager: ``record(step, obs, action)`` per step; files appear on success."""

    def __init__(self, video_path, mcap_path, goal: np.ndarray):
        self.video_path, self.mcap_path, self.goal = video_path, mcap_path, goal

    def __enter__(self):
        from mcap.well_known import MessageEncoding, SchemaEncoding
        from mcap.writer import Writer

        self._stack = contextlib.ExitStack()
        video_tmp = self._stack.enter_context(atomic_path(self.video_path, suffix=".mp4"))
        mcap_tmp = self._stack.enter_context(atomic_path(self.mcap_path, suffix=".mcap"))
        self.video = cv2.VideoWriter(
            str(video_tmp), cv2.VideoWriter_fourcc(*"mp4v"), FPS, VIDEO_SIZE
        )
        self._stream = open(mcap_tmp, "wb")  # noqa: SIM115 - closed in __exit__.
        self.mcap = Writer(self._stream)
        self.mcap.start(profile="", library="steve-audio")

        def channel(topic, schema_name, schema):
            schema_id = self.mcap.register_schema(
                name=schema_name,
                encoding=SchemaEncoding.JSONSchema,
                data=json.dumps(schema).encode(),
            )
            return self.mcap.register_channel(
                topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
            )

        self.channels = {
            "camera": channel("/camera", "foxglove.CompressedImage", COMPRESSED_IMAGE_SCHEMA),
            "action": channel("/action", "steve_audio.Action", JSON_OBJECT_SCHEMA),
            "inventory": channel("/inventory", "steve_audio.Inventory", JSON_OBJECT_SCHEMA),
            "goal": channel("/goal", "steve_audio.GoalEmbedding", JSON_OBJECT_SCHEMA),
        }
        self._write("goal", 0, {"embedding": np.asarray(self.goal).reshape(-1).tolist()})
        return self

    def _write(self, channel: str, step: int, message: dict) -> None:
        time_ns = step * STEP_NS
        self.mcap.add_message(
            channel_id=self.channels[channel],
            log_time=time_ns,
            publish_time=time_ns,
            data=json.dumps(message).encode(),
        )

    def record(self, step: int, obs: dict, action) -> None:
        """Frame and inventory of ``obs``; ``action`` is what the agent did on seeing it."""
        frame = cv2.resize(
            np.asarray(obs["pov"], np.uint8), VIDEO_SIZE, interpolation=cv2.INTER_LINEAR
        )
        bgr = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
        self.video.write(bgr)
        ok, jpeg = cv2.imencode(".jpg", bgr)
        time_ns = step * STEP_NS
        self._write(
            "camera",
            step,
            {
                "timestamp": {"sec": time_ns // 1_000_000_000, "nsec": time_ns % 1_000_000_000},
                "frame_id": "pov",
                "format": "jpeg",
                "data": base64.b64encode(jpeg.tobytes()).decode() if ok else "",
            },
        )
        self._write("inventory", step, to_jsonable(obs.get("inventory", {})))
        if action is not None:
            self._write("action", step, to_jsonable(action))

    def __exit__(self, exc_type, exc, tb):
        self.video.release()
        self.mcap.finish()
        self._stream.close()
        return self._stack.__exit__(exc_type, exc, tb)
