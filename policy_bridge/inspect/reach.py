"""What tasks a goal reaches: of the dataset windows nearest to it, how many belong to each
task (the rows' own ``task``), and which goals are one goal in all but name.

A goal asks the policy for the moments nearest to it, so the tasks of those moments are the
tasks it asks for, whatever its prompt was meant to say. Its nearest *other goal* says
nothing of that: with one prompt per task it is always of another task.
"""

import dataclasses
import math

import numpy as np

# Goals whose cosine is at least this are named as one group: at 0.99 two unit vectors are
# 8 degrees apart, closer than the windows of one moment usually are to each other, so the
# policy is asked for the same thing by both.
COLLAPSE_COSINE = 0.99
# A goal is flagged when fewer than this share of its nearest windows are of its own task.
OWN_TASK_SHARE = 0.5
TOP_SHARE = 0.01  # The wider neighbourhood: the top 1 % of the rows (at least one row).


def top_share_count(rows: int, share: float = TOP_SHARE) -> int:
    """How many rows the top ``share`` of ``rows`` is: rounded up, at least one."""
    return max(1, math.ceil(rows * share - 1e-9))


def task_shares(tasks: list[str]) -> dict[str, float]:
    """{task: share of ``tasks``}, largest first (ties: by name)."""
    counts: dict[str, int] = {}
    for task in tasks:
        counts[task] = counts.get(task, 0) + 1
    ordered = sorted(counts.items(), key=lambda item: (-item[1], item[0]))
    return {task: count / len(tasks) for task, count in ordered}


@dataclasses.dataclass(frozen=True)
class GoalReach:
    """The tasks of one goal's nearest windows."""

    task: str  # The goal's own task.
    shares: dict[str, float]  # Of its top-k moments, by task, largest first.
    wide_shares: dict[str, float]  # Of its top 1 % of rows.
    own_known: bool  # Whether the goal's task is a task of any row.

    @property
    def top_task(self) -> str:
        return next(iter(self.shares))

    @property
    def margin(self) -> float:
        """The top task's share less the next one's (the whole share when there is one)."""
        values = list(self.shares.values())
        return values[0] - (values[1] if len(values) > 1 else 0.0)

    @property
    def own_share(self) -> float:
        return self.shares.get(self.task, 0.0)

    @property
    def flagged(self) -> bool:
        """Most of its nearest windows belong to other tasks than its own."""
        return self.own_known and self.own_share < OWN_TASK_SHARE

    def record(self) -> dict:
        return {
            "top_k_shares": _rounded(self.shares),
            "top_share_shares": _rounded(self.wide_shares),
            "top_task": self.top_task,
            "margin": round(self.margin, 6),
            "own_task_share": round(self.own_share, 6) if self.own_known else None,
            "flagged": self.flagged,
        }


def _rounded(shares: dict[str, float]) -> dict[str, float]:
    return {task: round(share, 6) for task, share in shares.items()}


def goal_reach(
    goal_task: str, near_tasks: list[str], wide_tasks: list[str], row_tasks: set[str]
) -> GoalReach:
    """The reach of a goal of ``goal_task`` whose top-k moments are of ``near_tasks`` and
    whose top 1 % of rows of ``wide_tasks``; ``row_tasks``: every task the rows have."""
    return GoalReach(
        goal_task, task_shares(near_tasks), task_shares(wide_tasks), goal_task in row_tasks
    )


@dataclasses.dataclass(frozen=True)
class TaskReach:
    """The goals of one task: how many, the share of their nearest windows that are of
    their own task, and how many of them are flagged."""

    task: str
    goals: int
    own_share: float | None  # None: no row has this task.
    flagged: int

    def record(self) -> dict:
        own = None if self.own_share is None else round(self.own_share, 6)
        return {**dataclasses.asdict(self), "own_share": own}


def task_reach(reaches: list[GoalReach], near_counts: list[int]) -> list[TaskReach]:
    """Per task of the goals, in name order: its goals' nearest windows of their own task,
    over all of their nearest windows (``near_counts``: how many each goal has)."""
    result = []
    for task in sorted({reach.task for reach in reaches}):
        members = [i for i, reach in enumerate(reaches) if reach.task == task]
        known = reaches[members[0]].own_known
        own = sum(reaches[i].own_share * near_counts[i] for i in members)
        total = sum(near_counts[i] for i in members)
        flagged = sum(reaches[i].flagged for i in members)
        result.append(TaskReach(task, len(members), own / total if known else None, flagged))
    return result


def collapsed_groups(cosines: np.ndarray, threshold: float = COLLAPSE_COSINE) -> list[list[int]]:
    """Groups of two or more goals joined by cosines of at least ``threshold`` (a goal in a
    group reaches another of it through such pairs), each sorted, by their first goal."""
    count = len(cosines)
    group = list(range(count))

    def root(i: int) -> int:
        while group[i] != i:
            i = group[i]
        return i

    for i in range(count):
        for j in range(i + 1, count):
            if cosines[i, j] >= threshold:
                group[root(j)] = root(i)
    members: dict[int, list[int]] = {}
    for i in range(count):
        members.setdefault(root(i), []).append(i)
    return sorted((m for m in members.values() if len(m) > 1), key=lambda m: m[0])
