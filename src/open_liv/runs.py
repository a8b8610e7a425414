"""A learner's run folder, one scaffold for `liv train` and `liv bc train` (and every learner after
them): the folder's claim, the one resume rule and the `--steps` extension, checkpoints (atomic, one
naming, the last good one on load), `metrics.jsonl`, Ctrl-C and SIGTERM, and the progress bar.

A run folder holds `checkpoints/step_XXXXXXXX.pt` and `metrics.jsonl`, plus what the learner keeps
beside them (its settings record, final weights, curves). A learner's loop asks `Stop.requested` after
each step and, when set, writes a checkpoint and returns; the command prints `resume_line` and exits
with `Stop.exit_code` (130 for Ctrl-C, 143 for SIGTERM, as a shell reports a process those signals
ended).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import threading
from pathlib import Path
from typing import Any, Callable, Iterable

import torch

from .jobs import (
    SettingError,
    SettingFileMissing,
    append_file,
    atomic_path,
    atomic_write_text,
    check_no_link_inside,
    claimed_folder,
    is_disk_full,
    literal,
    naming_disk_full,
    own_path,
    resume_with,
)
from .weights import CheckpointError

log = logging.getLogger("open_liv")

CHECKPOINTS = "checkpoints"
METRICS = "metrics.jsonl"

Evaluate = Callable[[Any, int], dict[str, float]]
"""A periodic evaluation a job passes to a learner: (the model being trained, the step) -> metrics."""


# --- the folder ---------------------------------------------------------------------------------------

def claimed_run(run: str | os.PathLike, command: str, *, own_files: tuple[str, ...],
                check_new: Callable[[Path], None] | None = None, inputs: tuple = (), flag: str = "--out"):
    """`run` as the folder of `liv <command>` for a `with` block, in the jobs layer's one scheme
    (`jobs.claimed_folder`): locked first, then `check_new(run)` for a new run (the learner's refusal of
    a folder that holds a run already), then claimed (never another command's folder nor inside an
    input). `own_files`: what marks a run folder this command wrote before folders carried a marker
    (adopted, so old runs resume). `flag`: the one that named `run` (`--resume` for a continued run), in
    the refusals. `inputs`: everything the learner reads (files, folders, ModelSpecs: their model folder
    and weights file), so that no learner writes inside what it reads."""
    return claimed_folder(run, command, flag, own_files=own_files, inputs=input_paths(inputs), check=check_new)


def input_paths(inputs: Iterable) -> tuple[Path, ...]:
    """The files and folders `inputs` name on disk: paths as given, a ModelSpec's model folder (or file)
    and weights file where they exist (an architecture name or a weights tag is none); None skipped."""
    from .modelspec import ModelSpec

    paths: list[Path] = []
    for given in inputs:
        if isinstance(given, ModelSpec):
            paths += [Path(p) for p in (given.model, given.pretrained) if p is not None and Path(p).exists()]
        elif given is not None:
            paths.append(Path(given))
    return tuple(paths) + tuple(owner for owner in map(weights_owner, paths) if owner is not None)


def weights_owner(path: Path) -> Path | None:
    """The folder a weights file belongs to, which a command reading the file reads too: the run of a
    checkpoint in RUN/checkpoints (a folder open-liv made: its marker), or the model folder of a
    model.safetensors beside an open-liv config.json. None for a file of neither."""
    from .jobs import MARKER, written_here

    if not path.is_file():
        return None
    if path.parent.name == CHECKPOINTS and (path.parent.parent / MARKER).is_file():
        return path.parent.parent
    if written_here(path.parent / "config.json"):
        return path.parent
    return None


def resume_settings(saved, given: dict[str, Any], resumable: Iterable[str], *, run: str | os.PathLike,
                    done: int | None = None, steps: str = "steps"):
    """The one resume rule (`jobs.resume_with`: only `resumable` settings may change) and the `--steps`
    rule: a run continues to `steps` steps in all, never below the `done` it has trained."""
    config = resume_with(saved, given, resumable, run=run)
    total = getattr(config, steps)
    if total < 1:
        raise SettingError("{} must be >= 1; got " + str(total), steps)
    if done is not None and total < done:
        raise SettingError("{} " + f"{total}: " + literal(run) + f" has trained {done} steps already; give "
                           + "{} " + f">= {done} to continue it (a run is never cut back)", steps, steps)
    return config


# --- the settings record ------------------------------------------------------------------------------

class RecordError(ValueError):
    """A run's settings record (rl.json, policy.json) that does not parse; the message names the file and the key."""


def _fits(value: Any, hint: Any) -> str | None:
    """Why `value` (read from JSON) is not of type `hint`, as `key: problem` text; None when it is."""
    import types
    import typing

    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return None
    if origin in (typing.Union, types.UnionType):
        problems = [_fits(value, a) for a in args]
        if any(p is None for p in problems):
            return None
        nested = [p for p, a in zip(problems, args) if dataclasses.is_dataclass(a) and isinstance(value, dict)]
        return nested[0] if nested else f": {_shown_value(value)}, not {_described(hint)}"
    if isinstance(hint, dict):  # a schema: an object with these keys
        if not isinstance(value, dict):
            return f": {_shown_value(value)}, not an object"
        return _schema_problem(value, hint, ".")
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            return f": {_shown_value(value)}, not an object of {hint.__name__}'s settings"
        return config_problem(hint, value)
    if origin is list:
        if not isinstance(value, list):
            return f": {_shown_value(value)}, not {_described(hint)}"
        for i, item in enumerate(value):
            problem = _fits(item, args[0]) if args else None
            if problem is not None:
                return f"[{i}]{problem}"
        return None
    ok = {type(None): value is None, bool: isinstance(value, bool), str: isinstance(value, str),
          Path: isinstance(value, str), int: isinstance(value, int) and not isinstance(value, bool),
          float: isinstance(value, (int, float)) and not isinstance(value, bool),
          dict: isinstance(value, dict)}.get(origin or hint, True)  # a type not known here: the config's checks
    if origin is typing.Literal:
        ok = any(value == a and type(value) is type(a) for a in args)
    return None if ok else f": {_shown_value(value)}, not {_described(hint)}"


def _shown_value(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _described(hint: Any) -> str:
    import types
    import typing

    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_described(a) for a in args)
    if origin is typing.Literal:
        return "one of " + ", ".join(json.dumps(a) for a in args)
    if origin is list:
        return "a list" + (f" of {_described(args[0]).removeprefix('a ').removeprefix('an ')}s" if args else "")
    return {type(None): "null", bool: "true or false", str: "a string", Path: "a path (a string)", int: "an integer",
            float: "a number", dict: "an object"}.get(origin or hint, getattr(hint, "__name__", str(hint)))


def config_problem(config_type, record: dict) -> str | None:
    """Why `record` (a config's `to_dict`, read back) does not make a `config_type`, as `.key: problem`
    text; None when each recorded setting has its field's type (a missing one takes its default). A key
    that is no field is a problem where the type's `from_dict` refuses it (a ModelSpec's), and left out
    where that leaves it out: a type that says so (`record_keeps_unknown = True`) reads records of other
    versions."""
    import typing

    hints = typing.get_type_hints(config_type)
    unknown = sorted(set(record) - {f.name for f in dataclasses.fields(config_type)})
    if unknown and not getattr(config_type, "record_keeps_unknown", False):
        return f".{unknown[0]}: not a setting of {config_type.__name__}"
    for f in dataclasses.fields(config_type):
        if f.name not in record:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                return f".{f.name}: missing"
            continue
        problem = _fits(record[f.name], hints[f.name])
        if problem is not None:
            return f".{f.name}{problem}"
    return None


def _schema_problem(record: dict, schema: dict[str, Any], prefix: str = "") -> str | None:
    for key, hint in schema.items():
        problem = _fits(record[key], hint) if key in record else _fits(None, hint) and ": missing"
        if problem is not None:
            return f"{prefix}{key}{problem}"
    return None


def check_record(path: str | os.PathLike, record: Any, schema: dict[str, Any]) -> dict:
    """`record`, read from the JSON file at `path`, checked against `schema` ({key: type}; a config
    dataclass checks each of its settings, a dict each of its keys as a schema; a key whose type admits
    None may be missing): a RecordError names the file and the first key that is missing or of another
    type, so that a damaged record is one line, not a KeyError or a TypeError."""
    if not isinstance(record, dict):
        raise RecordError(f"{path}: {_shown_value(record)} is not a run's settings record (a JSON object): the "
                          "run's settings record is damaged: restore it from a copy, or start a new run")
    problem = _schema_problem(record, schema)
    if problem is not None:
        raise RecordError(f"{path}: {problem}; the run's settings record is damaged: restore it from a copy, or "
                          "start a new run")
    return record


# --- checkpoints --------------------------------------------------------------------------------------

def checkpoint_paths(run: str | os.PathLike) -> list[Path]:
    """A run's checkpoints, oldest first."""
    return sorted((Path(run) / CHECKPOINTS).glob("step_*.pt"))


def checkpoint_path(run: str | os.PathLike, step: int) -> Path:
    """Where a run's checkpoint of `step` goes (one naming for every learner)."""
    return Path(run) / CHECKPOINTS / f"step_{step:08d}.pt"


def checkpoint_step(path: Path) -> int:
    return int(path.stem.split("_")[1])


def save_atomically(state: dict, path: Path, *, resume: str, restart: str = "run the same command again") -> Path:
    """`torch.save(state)` to `path` atomically (`jobs.atomic_path`: the partial file is removed on any
    error). A full disk or quota is a `jobs.DiskFullError` naming `path`, the checkpoint before it (never
    written over, so intact) and `resume`, the command that continues from it (`restart` where there is
    none yet)."""
    previous = [p for p in sorted(path.parent.glob("step_*.pt")) if p.name < path.name]
    then = (f"the previous checkpoint, {previous[-1]}, is intact: free some space and continue with `{resume}`"
            if previous else f"there is no earlier checkpoint: free some space and {restart}")
    with naming_disk_full(path, then), atomic_path(path) as tmp:
        try:
            torch.save(state, tmp)
        except (RuntimeError, OSError) as e:
            if not is_disk_full(e) and out_of_space(e, tmp):  # one with its errno (a quota) is named as it is
                import errno

                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) from e  # named by naming_disk_full
            raise
    return path


_SHORT_WRITE_TEXTS = ("unexpected pos", "file write failed")
"""torch.save's zip writer's words for a write cut short: it gives no errno ("[enforce fail at
inline_container.cc:672] . unexpected pos 44480 vs 44400"), and a short write means a full disk or quota."""

_FREE_MARGIN = 1 << 20
"""Bytes free below which a failed write is taken for a full disk, whatever the writer's words."""


def out_of_space(error: BaseException, path: str | os.PathLike) -> bool:
    """`error`, raised writing `path`, is a full disk or quota: by its errno or words (`jobs.is_disk_full`),
    by torch's writer's words for a short write, or because `path`'s disk has (almost) no space left."""
    import shutil

    if is_disk_full(error) or any(t in str(error).lower() for t in _SHORT_WRITE_TEXTS):
        return True
    try:
        return shutil.disk_usage(Path(path).parent).free < _FREE_MARGIN
    except OSError:
        return False


def save_checkpoint(run: str | os.PathLike, step: int, state: dict, *, resume: str,
                    restart: str = "run the same command again", keep: int | None = None) -> Path:
    """Write `state` as the run's checkpoint of `step`, atomically (see `save_atomically`); keep only the
    newest `keep` checkpoints when given."""
    path = checkpoint_path(run, step)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_atomically(state, path, resume=resume, restart=restart)
    if keep is not None:
        for old in checkpoint_paths(run)[:-keep]:
            old.unlink()
    return path


def read_checkpoint(path: str | os.PathLike, format: str, what: str) -> dict:
    """The checkpoint at `path`, which must carry `{"format": format}`; anything else is a
    CheckpointError naming the file: cut short or corrupt, not `what` (e.g. "a `liv bc train`"), or a
    pickle of objects beyond tensors (never unpickled: it could run code)."""
    import pickle

    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"{path}: not {what} checkpoint: it holds pickled objects beyond tensors, which are "
                              f"never loaded (they could run code)") from e
    except Exception as e:  # a file cut short fails anywhere in torch.load's readers
        raise CheckpointError(f"{path}: unreadable checkpoint, cut short or corrupt ({str(e).splitlines()[0]})") from e
    if not isinstance(state, dict) or state.get("format") != format:
        raise CheckpointError(f"{path}: not {what} checkpoint")
    return state


def new_run_id() -> str:
    """A new run's identity, kept in its settings record and stamped on each of its checkpoints."""
    import uuid

    return uuid.uuid4().hex[:16]


def check_own_checkpoint(run: str | os.PathLike, path: str | os.PathLike, state: dict, run_id: str | None, *,
                         setting: str, checkpoint_setting: str | None = None) -> None:
    """Refuse a checkpoint that is not `run`'s own (a SettingError naming both): one outside
    RUN/checkpoints (the file there may link elsewhere), or one stamped (`state["run_id"]`) by another
    run than `run_id`, the run's own (copied in). Checkpoints of runs from before the stamp are told by
    their folder alone. `setting` named `run`; `checkpoint_setting`, where given, named `path`."""
    path, folder = Path(path), Path(run) / CHECKPOINTS
    named = ("{} " if checkpoint_setting else "") + literal(path)
    settings = ((checkpoint_setting,) if checkpoint_setting else ()) + (setting,)
    if path.absolute().parent.resolve() != folder.resolve():  # the folder, not the file: a link to a bigger disk
        owner = path.parent.parent if path.parent.name == CHECKPOINTS else None
        raise SettingError(named + " is not a checkpoint of {} " + literal(run) + " (its checkpoints are in "
                           + literal(folder) + ("" if owner is None else f"; this one is {literal(owner)}'s") + "): "
                           + "give one of its own" + ("" if owner is None else f", or the run {literal(owner)}"),
                           *settings)
    stamp = state.get("run_id")
    if run_id is not None and stamp is not None and stamp != run_id:
        raise SettingError(named + " was written by another run than {} " + literal(run) + f" (run id {stamp}; "
                           f"this run's is {run_id}): a checkpoint copied in from elsewhere; move it out of "
                           + literal(folder), *settings)


def check_run_model(spec, run: str | os.PathLike, setting: str) -> None:
    """A SettingFileMissing when the model folder or weights file a run recorded (a ModelSpec, its paths
    absolute since the run started) is gone: where it was, and that restoring it continues the run."""
    for what, recorded in (("model", spec.model), ("weights file", spec.pretrained)):
        if recorded is not None and Path(recorded).is_absolute() and not Path(recorded).exists():
            raise SettingFileMissing("{} " + literal(run) + f": the run's {what} is missing: it was "
                                     f"{literal(recorded)} (moved or deleted?); restore it there to continue (a "
                                     "run keeps the model it started with), or start a new run", setting)


def last_good_checkpoint(run: str | os.PathLike, format: str, what: str, *,
                         quiet: bool = False) -> tuple[Path, dict] | None:
    """The newest readable checkpoint of a run and its state (None when it has none). A newer one that
    cannot be read (a full disk, a copy cut short) is named in a warning and passed over; when every one
    is unreadable, a CheckpointError names each."""
    paths = checkpoint_paths(run)
    errors = []
    for path in reversed(paths):
        try:
            state = read_checkpoint(path, format, what)
        except CheckpointError as e:
            errors.append(str(e))
            continue
        if errors and not quiet:
            log.warning("%s; falling back to the checkpoint before it, %s (step %d)", "; ".join(errors), path.name,
                        state["step"])
        return path, state
    if errors:
        raise CheckpointError(f"{run}: no readable checkpoint:\n  " + "\n  ".join(errors))
    return None


def drop_checkpoints_after(run: str | os.PathLike, path: Path) -> None:
    """Remove the checkpoints newer than `path` (unreadable ones a resume passed over): the steps are redone."""
    for newer in [p for p in checkpoint_paths(run) if p.name > path.name]:
        newer.unlink()


# --- metrics.jsonl ------------------------------------------------------------------------------------

def read_metrics(path: str | os.PathLike) -> list[dict]:
    """The records of a metrics.jsonl (none when it is missing); a line cut short by a crash is skipped."""
    path = Path(path)
    records = []
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except ValueError:
                continue
            if isinstance(record, dict):
                records.append(record)
    return records


def truncate_metrics(path: str | os.PathLike, step: int) -> None:
    """Drop the records past `step` (written after the checkpoint a run resumes from) and any line cut
    short, atomically; the records kept are left byte for byte."""
    path = Path(path)
    if not path.exists():
        return

    def kept(line: str) -> bool:
        try:
            record = json.loads(line)
        except ValueError:
            return False
        return isinstance(record, dict) and record.get("step", 0) <= step

    lines = path.read_text().splitlines(keepends=True)
    good = [line if line.endswith("\n") else line + "\n" for line in lines if line.strip() and kept(line)]
    if good != lines:
        atomic_write_text(path, "".join(good))


class MetricsLog:
    """A run's metrics.jsonl, appended one record per line and flushed, so that a kill loses at most the
    line being written (`read_metrics` skips it); TensorBoard beside it when `tensorboard` names a folder
    and TensorBoard is installed. `enabled=False`: writes nothing (the other ranks of a torchrun job)."""

    def __init__(self, run: str | os.PathLike, *, enabled: bool = True, tensorboard: str | None = None):
        self.enabled, self.tb, self.file = enabled, None, None
        if not enabled:
            return
        run = Path(run)
        run.mkdir(parents=True, exist_ok=True)
        self.file = append_file(run / METRICS, f"the metrics log of {run}")
        if tensorboard is not None:  # its writer makes its own files in the folder: no link there
            own_path(run / tensorboard, f"the TensorBoard folder of {run}", kind="folder")
            check_no_link_inside(run / tensorboard / "events")
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run / tensorboard))
            except ImportError:
                self.tb = None

    def log(self, step: int, metrics: dict[str, float]) -> None:
        if self.file is None:
            return
        with naming_disk_full(self.file.name, "free some space and continue the run (--resume)"):
            self.file.write(json.dumps({"step": step, **metrics}) + "\n")
            self.file.flush()
        if self.tb is not None:
            for k, v in metrics.items():
                self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None
        if self.tb is not None:
            self.tb.close()
            self.tb = None

    def __enter__(self) -> "MetricsLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- signals ------------------------------------------------------------------------------------------

EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143}
"""The exit status of a command a signal stopped (128 + the signal's number, as a shell reports it)."""


class Stop:
    """Ctrl-C (SIGINT) and SIGTERM (what a cluster scheduler sends before it kills a job) ask the loop
    to stop after the current step: `requested` names the signal, and the loop writes a checkpoint and
    returns. A second signal stops at once (KeyboardInterrupt). The handlers are installed for the `with`
    block (from the main thread only; elsewhere signals keep their handlers) and restored after it."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.requested: str | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = signal.Signals(signum).name

    @property
    def exit_code(self) -> int:
        return EXIT_CODES.get(self.requested or "", 0)

    def __enter__(self) -> "Stop":
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, previous in self._previous.items():
            signal.signal(s, previous)
        self._previous = {}


def resume_line(command: str, step: int, signal_name: str, how: str) -> str:
    """The line a stopped run prints: what stopped it, where its checkpoint is, and `how` to continue."""
    what = "Ctrl-C" if signal_name == "SIGINT" else signal_name
    return f"liv {command}: stopped by {what} at step {step}, checkpointed; continue with: {how}"


def progress_bar(total: int, initial: int, desc: str, *, enabled: bool = True, unit: str = "step"):
    """The learners' progress bar (tqdm), on stderr; off with `enabled=False` (--no-progress, other ranks)."""
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=not enabled, dynamic_ncols=True)
