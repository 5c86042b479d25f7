"""STEVE-1 rollouts conditioned on goal embeddings, with the paper's evaluation.

The loop talks to an environment with MineRL's interface (``seed``, ``reset``, ``step``) and an
agent with ``MineRLConditionalAgent``'s (``reset(cond_scale)``, ``get_action(obs, goal)``).
``load_steve1`` builds the real ones; tests pass scripted stand-ins with the same interface.
"""

import csv
import io
import json
import sys
from pathlib import Path

import numpy as np

from jaxclip.data.pairs import load_arrays
from jaxclip.errors import UserInputError, command, option
from jaxclip.fileio import write_json_atomic, write_text_atomic
from jaxclip.progress import progress
from policy_bridge.rollout.metrics import ITEM_WORDS, EpisodeMetrics, task_metric
from policy_bridge.rollout.recording import EpisodeRecorder

PAPER_SEEDS = (0, 87400, 1184, 87630, 15405, 3254, 41745, 37, 654336, 8362362)
# VPT's HumanSurvival settings, which STEVE-1 was trained and evaluated with.
VPT_ENV_KWARGS = dict(
    fov_range=[70, 70],
    frameskip=1,
    gamma_range=[2, 2],
    guiscale_range=[1, 1],
    resolution=[640, 360],
    cursor_size_range=[16.0, 16.0],
)
INSTALL_HINT = (
    "rollout needs the STEVE-1 agent and MineRL: install MineRL 1.0 (pip install "
    "git+https://github.com/minerllabs/minerl@v1.0.2, which needs a JDK 8) and STEVE-1 "
    "(git clone https://github.com/Shalev-Lifshitz/STEVE-1 && pip install -e STEVE-1)"
)
CSV_FIELDS = [
    "goal_index",
    "task",
    "modality",
    "file",
    "seed",
    "steps",
    "task_metric",
    "task_score",
    *ITEM_WORDS,
    "travel_distance",
]


MODALITIES = ("audio", "text", "visual")  # What a goal's prompt was.
UNKNOWN_MODALITY = "unknown"  # A goals file that does not say.


def load_goals(path) -> dict:
    """``goal`` (M, 512) float plus ``task``/``file``/``modality`` (M,) if present, with
    defaults; a ``modality`` must be one of ``MODALITIES`` (a file without one gives
    ``UNKNOWN_MODALITY``)."""
    arrays = load_arrays(path)
    goal = arrays.get("goal")
    if goal is None:
        found = ", ".join(sorted(arrays)) or "nothing"
        raise UserInputError(
            f"{path}: no 'goal' array (found: {found}); write one with `{command('goal')}`"
        )
    if goal.ndim != 2 or goal.shape[1] != 512 or goal.shape[0] == 0:
        raise UserInputError(f"{path}: goal has shape {goal.shape}, expected (M, 512), M > 0")
    if not np.issubdtype(goal.dtype, np.floating):
        raise UserInputError(
            f"{path}: goal is {goal.dtype}, not a float array: goals are embeddings"
        )
    if not np.isfinite(goal).all():
        raise UserInputError(f"{path}: goal holds NaN or Inf")
    count = goal.shape[0]
    goals = {"goal": goal.astype(np.float32)}
    for key, default in (("task", "goal"), ("file", ""), ("modality", UNKNOWN_MODALITY)):
        values = arrays.get(key)
        if values is not None and values.shape != (count,):
            raise UserInputError(f"{path}: {key} has shape {values.shape}, expected ({count},)")
        goals[key] = [str(v) for v in values] if values is not None else [default] * count
    unknown = sorted(set(goals["modality"]) - set(MODALITIES) - {UNKNOWN_MODALITY})
    if unknown:
        raise UserInputError(
            f"{path}: modality {unknown[0]!r} is not one of {', '.join(MODALITIES)}"
        )
    return goals


def load_steve1(weights, vpt_model, cond_scale: float):
    """(env, agent) of the real STEVE-1 stack; imported only here, so the rest runs without."""
    for path, flag in ((weights, option("steve1_weights")), (vpt_model, option("vpt_model"))):
        if not Path(path).is_file():
            raise UserInputError(f"{path}: file not found ({flag})")
    try:
        from minerl.herobraine.env_specs.human_survival_specs import HumanSurvival
        from steve1.utils.mineclip_agent_env_utils import make_agent
    except ImportError as error:
        raise UserInputError(f"{INSTALL_HINT} (missing: {error.name})") from None
    agent = make_agent(str(vpt_model), str(weights), cond_scale=cond_scale)
    env = HumanSurvival(**VPT_ENV_KWARGS).make()
    return env, agent


def run_episode(
    env,
    agent,
    goal: np.ndarray,
    *,
    seed: int,
    steps: int,
    cond_scale: float,
    recorder: EpisodeRecorder,
    progress=None,
) -> dict:
    """One episode: seed, then reset (REFERENCE §4), then ``steps`` guided actions."""
    env.seed(seed)  # Seeding after reset, as the original did, only affects the next reset.
    obs = env.reset()
    agent.reset(cond_scale)
    metrics = EpisodeMetrics()
    metrics.update(obs)
    taken = 0
    for step in range(steps):
        action = agent.get_action(obs, goal)
        recorder.record(step, obs, action)
        obs, _, done, _ = env.step(action)
        metrics.update(obs)
        taken = step + 1
        if progress is not None:
            progress.update(1)
        if done:
            break
    recorder.record(taken, obs, None)
    return {**metrics.result(), "steps": taken}


def episode_name(goal_index: int, seed: int) -> str:
    return f"goal{goal_index:03d}_seed{seed}"


def run_rollouts(goals: dict, env, agent, *, seeds, steps: int, cond_scale: float, out) -> list:
    """Every goal x seed; finished episodes (their ``episodes/*.json``) are skipped on rerun."""
    out = Path(out)
    episodes = out / "episodes"
    todo = [
        (i, seed)
        for i in range(len(goals["goal"]))
        for seed in seeds
        if not (episodes / f"{episode_name(i, seed)}.json").is_file()
    ]
    skipped = len(goals["goal"]) * len(seeds) - len(todo)
    if skipped:
        print(f"rollout: {skipped} finished episodes kept, {len(todo)} to run", file=sys.stderr)
    with progress(total=len(todo) * steps, desc="rollout", unit="step", file=sys.stderr) as bar:
        for goal_index, seed in todo:
            name = episode_name(goal_index, seed)
            goal = goals["goal"][goal_index][None]  # STEVE-1 wants (1, 512) float32.
            with EpisodeRecorder(
                out / "videos" / f"{name}.mp4", out / "mcap" / f"{name}.mcap", goal
            ) as recorder:
                result = run_episode(
                    env,
                    agent,
                    goal,
                    seed=seed,
                    steps=steps,
                    cond_scale=cond_scale,
                    recorder=recorder,
                    progress=bar,
                )
            metric = task_metric(goals["task"][goal_index])
            write_json_atomic(
                episodes / f"{name}.json",
                {
                    "goal_index": goal_index,
                    "task": goals["task"][goal_index],
                    "modality": goals["modality"][goal_index],
                    "file": goals["file"][goal_index],
                    "seed": seed,
                    "task_metric": metric,
                    "task_score": result[metric] if metric else None,
                    **result,
                },
            )
    rows = [json.loads(p.read_text()) for p in sorted(episodes.glob("*.json"))]
    write_results_csv(out / "results.csv", rows)
    return rows


def write_results_csv(path, rows: list[dict]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_FIELDS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(sorted(rows, key=lambda r: (r["goal_index"], r["seed"])))
    write_text_atomic(path, buffer.getvalue())
