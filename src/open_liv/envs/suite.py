"""The simulated suites behind one interface: every job that reaches a simulator (demos, plan, bc eval, RL,
the quickstart, the studies) asks `get_suite(name)` for envs and experts, never a suite's module itself.

A suite names its tasks (instructions and paraphrases), its cameras, its frame rate and episode length, makes
an env for a task at a seeded placement, gives success (`info["success"]`), a scripted expert, and the state
save/restore (`env.get_state()` / `env.set_state()`) that planning needs. Adding one is a module that defines
a `Suite` and one line in `SUITES` (or `register_suite` from user code).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from ..jobs import SettingError, literal
from ..tasks import SUITE_TASKS, Task, find_task

SUITES: dict[str, str] = {
    "metaworld": "open_liv.envs.metaworld:SUITE",
    "kitchen": "open_liv.envs.kitchen:SUITE",
}
"""Suite name -> "module:attribute" of its `Suite` (imported when first asked for)."""

DEFAULT_SUITE = "metaworld"

_LOADED: dict[str, "Suite"] = {}


@dataclass(frozen=True)
class Suite:
    """One simulated suite: its tables, and the functions that make its envs and experts.

    `make_env(task, size=, camera=, seed=, **options)` returns a gymnasium env whose `render()` is an RGB
    frame of `size` px, whose `step` reports `info["success"]` and whose `reset(seed=)` draws a placement;
    `expert(env)` returns a policy with `get_action(obs)` (and `reset()` where it keeps state) for the env's
    task; `state(obs)` the per-frame state vector a dataset stores.
    """

    name: str
    title: str
    tasks: Mapping[str, Task]
    default_tasks: tuple[str, ...]
    """What the quickstart and the studies train and score on."""
    cameras: tuple[str, ...]
    default_camera: str
    fps: int
    episode_steps: int
    """The env's step limit of an episode."""
    demo_steps: int
    """The step limit of an expert demonstration (`liv demos`' default)."""
    state_dim: int
    action_dim: int
    robot_type: str
    extra: str
    """The pip extra that installs the simulator."""
    make_env: Callable[..., Any]
    expert: Callable[[Any], Any]
    state: Callable[[np.ndarray], np.ndarray]
    options: tuple[str, ...] = ()
    """Render options only this suite has (e.g. MetaWorld's "hide_goal_marker")."""
    paper_tasks: tuple[str, ...] = ()
    notes: dict[str, str] = field(default_factory=dict)

    def task(self, name: str) -> Task:
        """A task by short name or simulator name; an unknown one (or another suite's) names this suite's."""
        return find_task(name, dict(self.tasks), self.name)

    def check_camera(self, camera: str) -> None:
        """Refuse a camera the suite lacks: a SettingError naming the camera setting (whatever command gives
        it), the suite and its cameras."""
        if camera not in self.cameras:
            raise SettingError("{}: " + literal(f"unknown camera {camera!r}; {self.title} cameras: "
                                                f"{', '.join(self.cameras)}"), "camera")

    def check_options(self, **options: Any) -> None:
        """Refuse a suite-only option set for a suite without it (`hide_goal_marker` outside MetaWorld)."""
        for name, value in options.items():
            if value and name not in self.options:
                owners = [s for s, target in SUITES.items() if s != self.name and name in _options_of(s)]
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"{flag} does not apply to the {self.name} suite"
                                 + (f" (it is a {', '.join(owners)} option)" if owners else "")
                                 + (f"; the {self.name} suite has no render options" if not self.options else
                                    f"; its options: {', '.join(self.options)}"))

    def env(self, task: str, *, size: int = 112, camera: str | None = None, seed: int = 0, **options: Any):
        """`make_env` with the task, camera and options checked first."""
        self.task(task)
        camera = camera or self.default_camera
        self.check_camera(camera)
        self.check_options(**options)
        return self.make_env(task, size=size, camera=camera, seed=seed,
                             **{k: v for k, v in options.items() if k in self.options})


MAX_EPISODES = 1_000
"""The most episodes per task (of each kind) one simulator job runs: a mistyped count is refused before
anything is written, instead of simulating for days into a dataset left half-written."""

MAX_RENDER_SIZE = 1024
"""The largest render side in pixels (as `liv train`'s largest input size): frames beyond it only cost memory."""


def check_at_most(config: Any, limits: Mapping[str, tuple[int, str]]) -> None:
    """Refuse a count or size above its stated maximum: `limits` maps a setting of `config` to (the
    maximum, why), and a value over it is a SettingError naming the setting (None: left out, the default)."""
    for name, (high, why) in limits.items():
        value = getattr(config, name)
        if value is not None and value > high:
            raise SettingError("{} must be <= " + literal(f"{high} ({why}); got {value}"), name)


def _options_of(name: str) -> tuple[str, ...]:
    try:
        return get_suite(name).options
    except (ImportError, ValueError):
        return ()


def suite_names() -> list[str]:
    return list(SUITES)


def suite_tasks(suite: str) -> dict[str, Task]:
    """A suite's task table: a built-in suite's without importing its simulator, another's from its module."""
    if suite in SUITE_TASKS:
        return SUITE_TASKS[suite]
    return dict(get_suite(suite).tasks)


def suite_task(name: str, suite: str) -> Task:
    """A task of any suite (built-in or registered); an unknown one names the suite's tasks."""
    return find_task(name, suite_tasks(suite), suite)


def register_suite(name: str, target: "str | Suite") -> None:
    """Add a suite: a `Suite`, or "module:attribute" naming one (imported when first asked for)."""
    if isinstance(target, Suite):
        _LOADED[name] = target
        SUITES[name] = f"{type(target).__module__}:<registered>"
    else:
        SUITES[name] = target
        _LOADED.pop(name, None)


def get_suite(name: str) -> Suite:
    """The suite called `name`; an unknown name lists the suites, a missing simulator names its extra."""
    if name in _LOADED:
        return _LOADED[name]
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; suites: {', '.join(SUITES)}")
    module, _, attribute = SUITES[name].partition(":")
    try:
        suite = getattr(importlib.import_module(module), attribute)
    except ImportError as e:
        extra = "sim" if name in ("metaworld", "kitchen") else name
        raise ImportError(f"the {name} suite needs its simulator: pip install 'open-liv[{extra}]' ({e})") from e
    if not isinstance(suite, Suite) or suite.name != name:
        raise TypeError(f"{SUITES[name]} is not the Suite called {name!r}")
    _LOADED[name] = suite
    return suite


def suite_of_dataset(render_info: Mapping[str, Any] | None) -> str | None:
    """The suite a dataset was rendered in, as `liv demos` records it (None when not recorded)."""
    suite = (render_info or {}).get(SUITE_INFO)
    return suite if isinstance(suite, str) else None


SUITE_INFO = "render.suite"  # the camera feature's info key: which suite's simulator rendered the frames


def check_same_suite(suite: str, recorded: str | None, what: str) -> None:
    """Refuse to evaluate in `suite` something made in another (`recorded`), naming both."""
    if recorded is not None and recorded != suite:
        raise ValueError(f"{what} was made in the {recorded} suite, not the {suite} suite: evaluate it with "
                         f"--suite {recorded} (or train on {suite} data)")
