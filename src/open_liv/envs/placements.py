"""The one table of MetaWorld placement seeds: which seeds each use of the simulator draws its object
placements from. The ranges are disjoint (a test checks it), so no evaluation ever starts from a
placement a demo split trained on."""

from __future__ import annotations

import zlib

PLACEMENT_RANGES: dict[str, range] = {
    # `liv demos metaworld`: a task's env seed, start + dataset seed + crc32(task) % 100 000 (the env's
    # generator draws the episodes' placements from it)
    "demos/train": range(0, 1_000_003),
    "demos/heldout": range(1_000_003, 3_000_017),
    # `liv plan`: episode i with planner seed s resets to start + 10 000 s + i
    "planning": range(3_000_017, 5_000_011),
    # `liv bc eval`: a task's episode i resets to start + offset + 100 (crc32(task) % 100 000) + i
    "bc-eval": range(5_000_011, 5_000_011 + 100_000 * 100 + 100_000),
}


def _checked(use: str, seed: int) -> int:
    if seed not in PLACEMENT_RANGES[use]:
        first, last = PLACEMENT_RANGES[use][0], PLACEMENT_RANGES[use][-1]
        raise ValueError(f"placement seed {seed} of {use} falls outside its range {first}..{last} (it would "
                         f"reuse another split's placements); use a smaller seed or fewer episodes")
    return seed


def demo_seed(split: str, seed: int, task: str) -> int:
    """The env seed of a task's demos in `split` (train or heldout) with dataset seed `seed`."""
    return _checked(f"demos/{split}",
                    PLACEMENT_RANGES[f"demos/{split}"][0] + seed + zlib.crc32(task.encode()) % 100_000)


def planning_seed(seed: int, episode: int) -> int:
    """The reset seed of planning episode `episode` with planner seed `seed`."""
    return _checked("planning", PLACEMENT_RANGES["planning"][0] + 10_000 * seed + episode)


def bc_eval_seeds(task: str, episodes: int, offset: int = 0) -> list[int]:
    """The reset seeds of a task's `liv bc eval` episodes."""
    base = PLACEMENT_RANGES["bc-eval"][0] + offset + zlib.crc32(task.encode()) % 100_000 * 100
    return [_checked("bc-eval", base + i) for i in range(episodes)]
