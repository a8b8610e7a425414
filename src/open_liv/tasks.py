"""The language task tables of the simulated suites (MetaWorld, FrankaKitchen): one instruction per task
for training, and paraphrases that training never uses, to test rewards on wording a model has not seen."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Task:
    """A simulated task with its training instruction and held-out paraphrases; `env_name` is the name its
    simulator knows it by, `paper` the paper's name for it where the paper evaluates it."""

    name: str
    env_name: str
    instruction: str
    paraphrases: tuple[str, ...]
    suite: str = "metaworld"
    paper: str | None = None


TASKS: dict[str, Task] = {t.name: t for t in (
    Task("drawer-open", "drawer-open-v3", "open the drawer",
         ("pull the drawer out", "slide the drawer open", "pull open the drawer")),
    Task("drawer-close", "drawer-close-v3", "close the drawer",
         ("push the drawer shut", "slide the drawer closed", "push the drawer in")),
    Task("faucet-open", "faucet-open-v3", "turn the faucet on",
         ("open the tap", "rotate the faucet handle to open it", "turn on the tap")),
    Task("faucet-close", "faucet-close-v3", "turn the faucet off",
         ("close the tap", "rotate the faucet handle to close it", "turn off the tap")),
    Task("button-press", "button-press-v3", "press the button",
         ("push the button in", "push down the red button", "hit the button")),
    Task("door-open", "door-open-v3", "open the door",
         ("swing the door open", "pull the door open", "open the cabinet door")),
    Task("window-open", "window-open-v3", "open the window",
         ("slide the window open", "push the window to open it", "slide the window sideways to open it")),
    Task("window-close", "window-close-v3", "close the window",
         ("slide the window shut", "push the window closed", "slide the window sideways to close it")),
    Task("push", "push-v3", "push the puck to the goal",
         ("slide the puck to the target", "move the puck to the goal position", "shove the disc to the target")),
    Task("pick-place", "pick-place-v3", "pick up the puck and place it at the goal",
         ("grasp the puck and put it on the target", "lift the puck and move it to the goal",
          "pick the disc up and set it at the target")),
    # tasks single-task SAC learns early on MetaWorld: the RL study's pilot candidates (issue 52)
    Task("door-close", "door-close-v3", "close the door",
         ("swing the door shut", "push the door closed", "shut the cabinet door")),
    Task("button-press-topdown", "button-press-topdown-v3", "press the button from above",
         ("push the button down from the top", "press down on the button from above", "hit the button downward")),
    Task("plate-slide", "plate-slide-v3", "slide the plate into the goal",
         ("push the plate to the target", "slide the plate into the net", "shove the plate to the goal")),
    Task("handle-press", "handle-press-v3", "press the handle down",
         ("push the handle downward", "press down on the lever", "push the lever down")),
    Task("reach", "reach-v3", "reach the goal",
         ("move the gripper to the target", "put the hand at the goal position", "move the arm to the goal point")),
)}

DEFAULT_TASKS = ["drawer-open", "drawer-close", "faucet-open", "faucet-close", "button-press", "door-open"]
"""The six-task suite the quickstart and the studies train and score on."""

TEN_TASKS = [*DEFAULT_TASKS, "window-open", "window-close", "push", "pick-place"]
"""The reward study's `--suite ten`: the task table as it stood when that suite was run (the tasks added
since, for the RL study's pilot, are not in it)."""


KITCHEN_TASKS: dict[str, Task] = {t.name: t for t in (
    # the paper's five (R3M's kitchen tasks, with the paper's fixed instructions), then the env's other two
    Task("microwave", "microwave", "open microwave",
         ("open the microwave door", "pull the microwave door open", "swing the microwave open"),
         "kitchen", "kitchen_micro_open-v3"),
    Task("slide-cabinet", "slide cabinet", "slide cabinet",
         ("slide the cabinet door open", "push the sliding door to the side", "open the sliding cabinet"),
         "kitchen", "kitchen_sdoor_open-v3"),
    Task("hinge-cabinet", "hinge cabinet", "open left door",
         ("swing the cabinet door open", "pull the hinged cabinet door open", "open the wall cabinet's door"),
         "kitchen", "kitchen_ldoor_open-v3"),
    Task("bottom-burner", "bottom burner", "turn on stove",
         ("turn the stove knob", "switch the burner on", "twist the oven knob on"),
         "kitchen", "kitchen_knob1_on-v3"),
    Task("light-switch", "light switch", "switch on light",
         ("turn the light on", "flip the light switch", "push the light switch"),
         "kitchen", "kitchen_light_on-v3"),
    Task("top-burner", "top burner", "turn on the top burner",
         ("twist the top stove knob", "switch the upper burner on", "turn the upper oven knob"), "kitchen"),
    Task("kettle", "kettle", "move the kettle to the top burner",
         ("put the kettle on the back burner", "lift the kettle onto the top left burner",
          "move the kettle back"), "kitchen"),
)}

KITCHEN_PAPER_TASKS = [t.name for t in KITCHEN_TASKS.values() if t.paper]
"""The paper's five kitchen tasks (its task-mapping table), which the kitchen studies train and score on."""

SUITE_TASKS: dict[str, dict[str, Task]] = {"metaworld": TASKS, "kitchen": KITCHEN_TASKS}


def find_task(name: str, table: dict[str, Task], suite: str) -> Task:
    """A task of `table` (the suite `suite`'s) by short name or simulator name; an unknown one names the
    table's tasks, and the built-in suite it belongs to if it is another's."""
    for task in table.values():
        if name in (task.name, task.env_name):
            return task
    elsewhere = [s for s, other in SUITE_TASKS.items() if s != suite
                 and any(name in (t.name, t.env_name) for t in other.values())]
    hint = f" ({name!r} is a task of the {elsewhere[0]} suite: pass --suite {elsewhere[0]})" if elsewhere else ""
    label = "MetaWorld" if suite == "metaworld" else f"{suite} suite"
    raise ValueError(f"unknown {label} task {name!r}{hint}; known: {', '.join(table)}")


def get_task(name: str, suite: str = "metaworld") -> Task:
    """A task of a built-in suite by short name (`drawer-open`) or its simulator's name (`drawer-open-v3`)
    (`envs.suite.suite_task` finds registered suites' tasks too)."""
    if suite not in SUITE_TASKS:
        raise ValueError(f"unknown suite {suite!r}; built-in suites: {', '.join(SUITE_TASKS)}")
    return find_task(name, SUITE_TASKS[suite], suite)
