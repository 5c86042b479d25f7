"""The paper's programmatic evaluation of an episode (REFERENCE §4).

For each item word, the running maximum over the episode of the summed ``obs['inventory']``
counts of items whose name contains the word; plus the travel distance, the farthest
horizontal (x, z) distance from the start position, when the observation reports it.
"""

import math

ITEM_WORDS = {
    "dirt": "dirt",
    "log": "_log",
    "seeds": "seed",
    "sand": "sand",
    "cobblestone": "cobblestone",
    "leaves": "leaves",
}
# Prompt folders name tasks like get_wood or destroy_leaves: the metric that scores each.
TASK_METRIC_HINTS = {
    "dirt": "dirt",
    "wood": "log",
    "log": "log",
    "seed": "seeds",
    "sand": "sand",
    "cobblestone": "cobblestone",
    "leaves": "leaves",
}


def task_metric(task: str) -> str | None:
    """The metric that scores a task name (get_dirt -> dirt, get_wood -> log), or None."""
    for hint, metric in TASK_METRIC_HINTS.items():
        if hint in task.lower():
            return metric
    return None


def _position(obs):
    stats = obs.get("location_stats") if isinstance(obs, dict) else None
    if not stats or "xpos" not in stats or "zpos" not in stats:
        return None
    return float(stats["xpos"]), float(stats["zpos"])


class EpisodeMetrics:
    """Running maxima of inventory counts and of the distance travelled."""

    def __init__(self):
        self.best = dict.fromkeys(ITEM_WORDS, 0)
        self.start = None
        self.travel = None

    def update(self, obs) -> None:
        inventory = obs.get("inventory", {}) or {}
        for metric, word in ITEM_WORDS.items():
            count = sum(int(value) for item, value in inventory.items() if word in item)
            self.best[metric] = max(self.best[metric], count)
        position = _position(obs)
        if position is not None:
            self.start = self.start or position
            distance = math.dist(self.start, position)
            self.travel = max(self.travel or 0.0, distance)

    def result(self) -> dict:
        return {**self.best, "travel_distance": self.travel}
