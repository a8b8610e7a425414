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
