"""Output folders: checked before any work starts, so a long job never fails at its first write."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


class OutputError(ValueError):
    """An output path that cannot be written; the message names it and the reason."""


def writable_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Create `path` (and its parents) if needed and check that files can be written in it.

    Raises OutputError naming the path when it is a file, cannot be created, or is not writable.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{flag} {path}: is a file, not a folder; pick another {flag}")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        raise OutputError(f"{flag} {path}: cannot write there ({e.strerror or e}); pick a folder you can "
                          f"write to") from e
    return path


MARKER = ".open_liv_job"
"""The file in an output folder that names the command that made it."""


def is_inside(path: Path, folder: Path) -> bool:
    """`path` is `folder` or lies somewhere under it (links resolved)."""
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


def claim_folder(path: str | os.PathLike, command: str, flag: str = "--out", *,
                 own_files: tuple[str, ...] = (), inputs: tuple = ()) -> Path:
    """`path` as the output folder of `liv <command>`: created when missing, reused when that command made
    it. A folder another command made (its marker names it), or a non-empty one without a marker, is
    refused, so no command writes into another's folder or over files it did not make. `own_files`:
    files by which a folder this command wrote before markers existed is recognised (and adopted).
    `inputs`: the folders (or files) the command reads; the output may not lie inside one."""
    for given in inputs:
        if given is not None and Path(given).exists():
            # a folder input (a dataset, frame folder) holds no output; a file input is only not overwritten
            inside = is_inside(Path(path), Path(given)) if Path(given).is_dir() else (
                Path(path).resolve() == Path(given).resolve())
            if inside:
                raise OutputError(f"{flag} {path} lies inside {given}, which `liv {command}` reads; write it "
                                  f"elsewhere (no command writes into its own input)")
    path = writable_dir(path, flag)
    marker = path / MARKER
    entries = sorted(p.name for p in path.iterdir() if not p.name.startswith("."))  # not .gitkeep, .DS_Store
    if marker.is_file():
        made_by = marker.read_text().strip() or "?"
        if made_by != command and entries:  # (a claimed folder that holds nothing yet is anyone's)
            raise OutputError(f"{flag} {path} was made by `liv {made_by}`; `liv {command}` writes only into a new "
                              f"folder or one of its own: pick another {flag}")
        if made_by == command:
            return path
    elif entries and not (own_files and any((path / name).exists() for name in own_files)):
        shown = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
        raise OutputError(f"{flag} {path} is not empty ({shown}) and was not made by `liv {command}`; pick a new or "
                          f"empty folder (no command writes over files it did not make)")
    marker.write_text(command + "\n")
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write `text` to `path` through a temporary file in the same folder, renamed when complete: a
    reader sees the old content or the new, never a cut-short file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would make it private
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return path
