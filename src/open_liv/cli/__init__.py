"""The `liv` command: one table of subcommands, each parsed from its library config or the Args beside
its job, run, and printed; the command groups' handlers are in this package's modules."""

from __future__ import annotations

import importlib
import sys
from dataclasses import dataclass
from typing import Callable

import tyro


@dataclass(frozen=True)
class Command:
    """A `liv` subcommand: its one-line summary, and `load()`, which imports its flags' type (the
    library's config or the command's Args) and its handler only when the command is run, so that
    `liv --help` pays for neither torch nor the simulator. `given`: the handler is also told which
    flags were typed (a preset or a resume applies only those)."""

    summary: str
    load: Callable[[], tuple[type, Callable]]
    given: bool = False


def _command(name: str) -> Callable[[], tuple[type, Callable]]:
    """`load` of a command: "module.function" of this package, a function that imports and returns the
    command's flags type and its handler (only when the command runs)."""
    module, function = name.rsplit(".", 1)
    return lambda: getattr(importlib.import_module(f"{__name__}.{module}"), function)()


_COMMANDS: dict[str, Command | dict[str, Command]] = {
    "models": Command("List the model architectures with their input size, embedding width and size.",
                      _command("models.models_command")),
    "convert": Command("Convert foreign weights (LIV model.pt, OpenAI CLIP, open_clip) into a model directory.",
                       _command("models.convert_command")),
    "similarity": Command("Cosine similarity between image files and text goals.",
                          _command("models.similarity_command")),
    "reward": Command("Values and rewards of a video or a dataset's episode against a text or image goal.",
                      _command("rewards.reward_command")),
    "eval-reward": Command("Reward-quality metrics of a model on a dataset: VOC, goal confusion, success AUC.",
                           _command("rewards.eval_reward_command")),
    "embed": Command("Per-frame image and per-episode text embeddings of a dataset, as parquet.",
                     _command("rewards.embed_command")),
    "relabel": Command("Per-transition rewards of every frame of a dataset or replay buffer (--out, --into).",
                       _command("rewards.relabel_command")),
    "report": Command("A self-contained HTML reward report of an evaluation, a video or an episode.",
                      _command("rewards.report_command")),
    "plan": Command("Plan episodes of a suite's task with a reward (CEM/MPPI/random) from a warm start.",
                    _command("sim.plan_command")),
    "train": Command("Train a LIV model (presets: finetune, pretrain, cpu-small, cpu-small-vipl) or resume one.",
                     _command("learners.train_command"), given=True),
    "bc": {"train": Command("Behaviour cloning on frozen embeddings (the paper's LCBC).",
                            _command("learners.bc_train_command"), given=True),
           "eval": Command("Roll out a bc run's checkpoints in its suite on held-out placements.",
                           _command("learners.bc_eval_command"))},
    "rl": {"train": Command("SAC on a suite's task from a LIV reward of rendered frames (or oracle, sparse, mix).",
                            _command("rl.rl_train_command"), given=True),
           "eval": Command("Roll out an rl run's policy on held-out placements, scored in its reward and the env's.",
                           _command("rl.rl_eval_command"))},
    "data": {"check": Command("Validate a dataset: a summary and every problem found.",
                              _command("data.data_check_command"))},
    "demos": Command("A suite's demonstrations (scripted experts and failures) as a LeRobot dataset (--suite).",
                     _command("sim.demos_command")),
    "quickstart": Command("The main job on a CPU: demos, a tiny LIV trained from scratch, rewards vs untrained.",
                          _command("sim.quickstart_command")),
}


# `liv demos metaworld` (its spelling before the suite interface) and `liv demos kitchen` mean `--suite NAME`
_SUITE_WORDS = {"demos": ("metaworld", "kitchen")}


def _suite_word(argv: list[str]) -> list[str]:
    """`liv demos WORD ...` as `liv demos --suite WORD ...`; a --suite of another suite beside the word is
    refused naming both (neither is silently dropped)."""
    if len(argv) >= 2 and argv[1] in _SUITE_WORDS.get(argv[0], ()):
        rest = argv[2:]
        given = [rest[i + 1] for i, a in enumerate(rest[:-1]) if a == "--suite"]
        given += [a.split("=", 1)[1] for a in rest if a.startswith("--suite=")]
        other = [g for g in given if g != argv[1]]
        if other:
            from ..jobs import SettingError, literal

            raise SettingError(literal(f"`liv {argv[0]} {argv[1]}` names the {argv[1]} suite and ") + "{} "
                               + literal(f"{other[0]} another: give one of them (`liv {argv[0]} --suite "
                                         f"{other[0]}` or `liv {argv[0]} {argv[1]}`)"), "suite")
        return [argv[0], "--suite", argv[1], *rest]
    return argv


def _usage(commands: dict, prog: str) -> str:
    rows = []
    for name, entry in commands.items():
        if isinstance(entry, dict):
            rows += [(f"{name} {sub}", cmd.summary) for sub, cmd in entry.items()]
        else:
            rows.append((name, entry.summary))
    width = max(len(name) for name, _ in rows)
    return "\n".join([f"usage: {prog} COMMAND [FLAGS]", "", "commands:",
                      *(f"  {name:<{width}}  {summary}" for name, summary in rows), "",
                      f"`{prog} COMMAND --help` shows a command's flags."])


def _resolve(commands: dict, argv: list[str], prog: str) -> tuple[Command, str, list[str]]:
    """The command `argv` names, its full name, and the flags after it; `--help` or nothing shows the
    commands (exit 0), a name that is none of them exits 2."""
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(commands, prog))
        raise SystemExit(0)
    name, rest = argv[0], argv[1:]
    if name not in commands:
        names = ", ".join(commands)
        print(f"{prog}: unknown command {name!r}; commands: {names} (see `{prog} --help`)", file=sys.stderr)
        raise SystemExit(2)
    entry = commands[name]
    if isinstance(entry, dict):
        return _resolve(entry, rest, f"{prog} {name}")
    return entry, f"{prog} {name}", rest


def _show_library_messages() -> None:
    """The library reports through `logging` (skipped episodes, long texts, fallbacks); show them as `liv: ...`."""
    import logging

    class Stderr(logging.StreamHandler):
        @property
        def stream(self):  # whatever sys.stderr is now (a test's capture, a redirect)
            return sys.stderr

        @stream.setter
        def stream(self, value) -> None:
            pass

    logger = logging.getLogger("open_liv")
    if not logger.handlers:
        handler = Stderr()
        handler.setFormatter(logging.Formatter("liv: %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `liv` console script."""
    from ..data import DatasetError
    from ..jobs import SettingError
    from ..weights import CheckpointError

    argv = sys.argv[1:] if argv is None else argv
    _show_library_messages()
    try:
        command, prog, command_argv = _resolve(_COMMANDS, _suite_word(argv), "liv")
        kind, handler = command.load()
        args = tyro.cli(kind, args=command_argv, prog=prog)
        return handler(args, command_argv) if command.given else handler(args)
    except SettingError as e:
        print(f"liv: error: {e.with_flags()}", file=sys.stderr)
        return 1
    except (CheckpointError, DatasetError, FileNotFoundError, FileExistsError, ValueError, RuntimeError,
            PermissionError, FloatingPointError) as e:
        print(f"liv: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("liv: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `liv models | head -1`: the reader has gone; the rest of the output has no one to read it
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # and no second error at exit's flush
        return 141
    finally:
        from ..jobs import release_folders

        release_folders()


def console() -> int:
    """The console script: `main`, with stdout flushed here, where a reader that has gone is still caught."""
    import os

    status = main()
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    return status


if __name__ == "__main__":
    sys.exit(console())
