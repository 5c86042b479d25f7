"""Rollout tests with a scripted stand-in for MineRL and STEVE-1.

``ScriptedMinecraftEnv`` and ``ScriptedAgent`` are TEST DOUBLES with the interface of MineRL's
HumanSurvival env and STEVE-1's MineRLConditionalAgent. The real path, ``load_steve1``, builds
the real ones; it is only exercised here for its clear failure when they are not installed.
"""

import argparse
import base64
import json

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from experiments.cli.bridge import run_rollout
from jaxclip.fileio import save_npz_atomic
from policy_bridge.rollout.metrics import EpisodeMetrics, task_metric
from tests.conftest import assert_clean_failure


class ScriptedMinecraftEnv:
    """TEST DOUBLE for MineRL: attacking yields dirt every 3 steps, walking moves +x.

    The seed in force at reset adds ``seed % 5`` starting dirt, so the tests can see whether
    an episode was seeded before its reset.
    """

    def __init__(self):
        self.calls = []
        self.pending_seed = None

    def seed(self, seed):
        self.calls.append(("seed", seed))
        self.pending_seed = seed

    def reset(self):
        self.calls.append(("reset", self.pending_seed))
        self.t, self.x = 0, 0.0
        self.dirt = (self.pending_seed or 0) % 5
        return self._obs()

    def step(self, action):
        self.t += 1
        if action["attack"]:
            self.dirt += self.t % 3 == 0
        else:
            self.x += 1.0
        return self._obs(), 0.0, False, {}

    def _obs(self):
        pov = np.full((36, 64, 3), (self.t * 7) % 255, np.uint8)
        return {
            "pov": pov,
            "inventory": {"dirt": np.int64(self.dirt), "oak_log": 0},
            "location_stats": {"xpos": self.x, "ypos": 64.0, "zpos": 0.0},
        }


class ScriptedAgent:
    """TEST DOUBLE for MineRLConditionalAgent: attacks when goal[0, 0] > 0, else walks."""

    def __init__(self):
        self.resets, self.actions = [], 0

    def reset(self, cond_scale):
        self.resets.append(cond_scale)

    def get_action(self, obs, goal_embed):
        assert goal_embed.shape == (1, 512) and goal_embed.dtype == np.float32
        self.actions += 1
        return {"attack": np.array(int(goal_embed[0, 0] > 0)), "camera": np.zeros((1, 2))}


def write_goals(path):
    goal = np.zeros((2, 512), np.float32)
    goal[0, 0], goal[1, 0] = 1.0, -1.0
    save_npz_atomic(
        path,
        {
            "goal": goal,
            "task": np.array(["get_dirt", "go_swim"]),
            "file": np.array(["a.wav", "b.wav"]),
            "modality": np.array(["audio", "audio"]),
        },
    )
    return path


def rollout_args(goals, out, seeds, steps=9):
    return argparse.Namespace(
        goals=goals,
        steve1_weights="w",
        vpt_model="m",
        seeds=seeds,
        steps=steps,
        cond_scale=6.0,
        out=out,
    )


@pytest.fixture
def rolled(tmp_path):
    env, agent = ScriptedMinecraftEnv(), ScriptedAgent()
    goals = write_goals(tmp_path / "goals.npz")
    assert run_rollout(rollout_args(goals, tmp_path / "roll", [0, 7]), (env, agent)) == 0
    return tmp_path / "roll", env, agent, goals


def test_loop_seeds_before_reset_and_scores_the_paper_metrics(rolled):
    out, env, agent, _ = rolled
    assert env.calls == [("seed", 0), ("reset", 0), ("seed", 7), ("reset", 7)] * 2
    assert agent.resets == [6.0] * 4 and agent.actions == 4 * 9
    lines = (out / "results.csv").read_text().splitlines()
    assert lines[0].startswith("goal_index,task,modality,file,seed,steps,task_metric,task_score")
    rows = [json.loads(p.read_text()) for p in sorted((out / "episodes").glob("*.json"))]
    by_key = {(r["goal_index"], r["seed"]): r for r in rows}
    assert by_key[(0, 0)]["dirt"] == 3 and by_key[(0, 7)]["dirt"] == 2 + 3  # 9 steps -> 3 dirt
    assert by_key[(0, 0)]["task_score"] == 3 and by_key[(0, 0)]["task_metric"] == "dirt"
    assert by_key[(1, 0)]["travel_distance"] == 9.0 and by_key[(1, 0)]["task_score"] is None
    assert (out / "summary.png").stat().st_size > 0


def test_mcap_recording_reads_back(rolled):
    out, *_ = rolled
    with open(out / "mcap" / "goal000_seed0.mcap", "rb") as stream:
        messages = [
            (channel.topic, json.loads(message.data), schema.name)
            for schema, channel, message in make_reader(stream).iter_messages()
        ]
    topics = [topic for topic, _, _ in messages]
    assert topics.count("/camera") == 10 and topics.count("/inventory") == 10
    assert topics.count("/action") == 9 and topics.count("/goal") == 1
    goal = next(m for t, m, _ in messages if t == "/goal")["embedding"]
    assert len(goal) == 512 and goal[0] == 1.0
    _, camera, schema = next(x for x in messages if x[0] == "/camera")
    assert schema == "foxglove.CompressedImage"
    jpeg = cv2.imdecode(np.frombuffer(base64.b64decode(camera["data"]), np.uint8), 1)
    assert jpeg.shape == (160, 256, 3) and camera["format"] == "jpeg"


def test_video_is_256x160_at_20_fps(rolled):
    out, *_ = rolled
    capture = cv2.VideoCapture(str(out / "videos" / "goal001_seed7.mp4"))
    assert capture.get(cv2.CAP_PROP_FRAME_WIDTH) == 256
    assert capture.get(cv2.CAP_PROP_FRAME_HEIGHT) == 160
    assert capture.get(cv2.CAP_PROP_FPS) == 20
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 10
    capture.release()


def test_rerun_skips_finished_episodes(rolled):
    out, _, _, goals = rolled
    env, agent = ScriptedMinecraftEnv(), ScriptedAgent()
    assert run_rollout(rollout_args(goals, out, [0, 7, 3]), (env, agent)) == 0
    assert env.calls == [("seed", 3), ("reset", 3)] * 2  # Only the new seed's episodes.
    assert len((out / "results.csv").read_text().splitlines()) == 1 + 6


def test_running_max_keeps_the_best_count_after_placing():
    metrics = EpisodeMetrics()
    for count in (0, 2, 5, 1):
        metrics.update({"inventory": {"dirt": count, "birch_log": 1, "wheat_seeds": 2}})
    result = metrics.result()
    assert result["dirt"] == 5 and result["log"] == 1 and result["seeds"] == 2
    assert result["travel_distance"] is None
    assert task_metric("get_wood") == "log" and task_metric("destroy_leaves") == "leaves"


def test_missing_steve1_says_what_to_install(cli, tmp_path):
    goals = write_goals(tmp_path / "goals.npz")
    (tmp_path / "w.weights").write_bytes(b"x")
    (tmp_path / "2x.model").write_bytes(b"x")
    result = cli(
        "rollout",
        "--goals",
        goals,
        "--steve1-weights",
        tmp_path / "w.weights",
        "--vpt-model",
        tmp_path / "2x.model",
        "--out",
        tmp_path / "roll",
    )
    assert_clean_failure(result, "STEVE-1", "pip install")
    assert not (tmp_path / "roll").exists()


def test_goals_file_with_wrong_shape(cli, tmp_path):
    bad = tmp_path / "goals.npz"
    save_npz_atomic(bad, {"goal": np.zeros((2, 100), np.float32)})
    result = cli(
        "rollout",
        "--goals",
        bad,
        "--steve1-weights",
        "w",
        "--vpt-model",
        "m",
        "--out",
        tmp_path / "roll",
    )
    assert_clean_failure(result, "expected (M, 512)")
