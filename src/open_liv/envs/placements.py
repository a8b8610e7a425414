"""The one table of placement seeds (every suite's): which seeds each use of a simulator draws its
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
    # `liv rl train`: run seed s, episode k (counted over all sub-envs) resets to start + 1 000 000 s + k
    "rl/train": range(15_100_011, 15_100_011 + 1_000_000 * 100),
    # `liv rl train`'s evaluations and `liv rl eval`: set p, episode i resets to start + 1 000 p + i
    "rl/eval": range(115_100_011, 115_100_011 + 1_000 * 100),
    # `benchmarks/kitchen_experts.py`, the experts' success table: a task's episode i resets to
    # start + 1 000 (crc32(task) % 1 000) + i, placements no expert was tuned on
    "experts": range(115_200_011, 115_200_011 + 1_000 * 1_000),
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


def rl_train_seed(seed: int, episode: int) -> int:
    """The reset seed of training episode `episode` (counted over all sub-envs) of an RL run with seed `seed`."""
    if not 0 <= episode < 1_000_000:
        raise ValueError(f"RL training episode {episode} is outside 0..999999 (the placement table's room per seed)")
    return _checked("rl/train", PLACEMENT_RANGES["rl/train"][0] + 1_000_000 * seed + episode)


def rl_eval_seeds(episodes: int, placement_set: int = 0) -> list[int]:
    """The reset seeds of an RL evaluation's episodes: held out, the same for every run and seed."""
    if not 0 < episodes <= 1_000:
        raise ValueError(f"an RL evaluation has 1..1000 episodes per placement set; got {episodes}")
    base = PLACEMENT_RANGES["rl/eval"][0] + 1_000 * placement_set
    return [_checked("rl/eval", base + i) for i in range(episodes)]


def expert_check_seeds(task: str, episodes: int) -> list[int]:
    """The reset seeds of a task's episodes in the experts' success table."""
    if not 0 < episodes <= 1_000:
        raise ValueError(f"the experts' table has 1..1000 episodes per task; got {episodes}")
    base = PLACEMENT_RANGES["experts"][0] + 1_000 * (zlib.crc32(task.encode()) % 1_000)
    return [_checked("experts", base + i) for i in range(episodes)]
