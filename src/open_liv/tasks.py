"""The language task table of the MetaWorld suite: one instruction per task for training, and
paraphrases that training never uses, to test rewards on wording a model has not seen."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Task:
    """A MetaWorld v3 task with its training instruction and held-out paraphrases."""

    name: str
    env_name: str
    instruction: str
    paraphrases: tuple[str, ...]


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
)}

DEFAULT_TASKS = ["drawer-open", "drawer-close", "faucet-open", "faucet-close", "button-press", "door-open"]
"""The six-task suite the quickstart and the studies train and score on."""


def get_task(name: str) -> Task:
    """A task by short name (`drawer-open`) or MetaWorld name (`drawer-open-v3`)."""
    for task in TASKS.values():
        if name in (task.name, task.env_name):
            return task
    raise ValueError(f"unknown MetaWorld task {name!r}; known: {', '.join(TASKS)}")
