"""The parts every folder-writing command shares: output folders checked before any work starts (so a
long job never fails at its first write) and owned by the command that made them, atomic writes,
a settings record that refuses a rerun with other settings and names what differs, and one process
pool for simulator work."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator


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


def found_at(path: str | os.PathLike) -> str:
    """What is at `path`, links not followed, for a message: "a link to T", "a folder", "a file", "a fifo",
    "a device", "nothing"."""
    try:
        mode = os.lstat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):  # (a file where a folder on the way should be)
        return "nothing"
    if stat.S_ISLNK(mode):
        return f"a link to {os.readlink(os.fspath(path))}"
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISREG(mode):
        return "a file"
    return "a fifo" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "a device"


def own_path(path: str | os.PathLike, what: str, *, kind: str = "file") -> bool:
    """Whether `path`, a name open-liv makes itself in or beside a user's path (`what`: "the lock file of
    --out X"), holds its plain `kind` ("file" or "folder"): True, or False when nothing is there. Anything
    else, a link above all, is an OutputError naming it and what to remove: no file the project writes
    follows a link it did not make (writing through one writes wherever it points)."""
    there = found_at(path)
    if there == "nothing":
        return False
    if there == f"a {kind}":
        return True
    raise OutputError(f"{path} ({what}) is {there}; open-liv makes this {kind} itself and writes nothing through a "
                      f"link or over what it did not make: remove it (rm {'-r ' if there == 'a folder' else ''}"
                      f"{path}) and run the command again")


MARKER = ".open_liv_job"
"""The file in an output folder that names the command that made it."""

LOCK = ".open_liv.lock"
"""The file in an output folder that its writer holds locked (flock) for its life: pid, command, start."""

log = logging.getLogger("open_liv")


class FolderBusy(OutputError):
    """Another live process writes the folder; the message names its pid and command."""


class FolderLock:
    """One process's hold on an output folder (see `lock_folder`); `release()` or a `with` block ends it."""

    def __init__(self, folder: Path, fd: int):
        self.folder, self.fd, self.count = folder, fd, 1

    def release(self) -> None:
        self.count -= 1
        if self.count > 0 or self.fd < 0:
            return
        if _held.get(self.folder) is self:
            del _held[self.folder]
        with contextlib.suppress(OSError):
            if _same_file(self.folder / LOCK, self.fd):  # not a newer holder's (the folder made anew meanwhile)
                os.unlink(self.folder / LOCK)  # a clean end leaves no lock file behind (a kill -9 leaves its record)
        os.close(self.fd)  # closing the descriptor drops the flock
        self.fd = -1

    def __enter__(self) -> "FolderLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


_held: dict[Path, FolderLock] = {}


def _same_file(path: Path, fd: int) -> bool:
    try:  # (lstat: a link put where the lock file was is not it)
        return os.lstat(path).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
        return False


def _open_lock(lock: Path, flag: str, named: str) -> int:
    """The lock file's descriptor, opened (created when missing) without following a link: a link, a
    folder, a fifo or a file that cannot be opened for writing there is an OutputError naming it and the fix.
    `named`: the folder, as messages name it ("--out X", "the parts folder of --out X")."""
    import errno

    own_path(lock, f"the lock file of {named}")  # a link or a folder, named before the open would fail
    try:  # O_NOFOLLOW: a link put there after that check is refused too, never written through
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o666 & ~_umask())
    except OSError as e:
        if e.errno in (errno.ELOOP, errno.EISDIR):
            own_path(lock, f"the lock file of {named}")
        why = ("it is immutable (chattr +i) or another user's" if e.errno in (errno.EPERM, errno.EACCES)
               else "it cannot be opened")
        raise OutputError(f"{named}: cannot open its lock file {lock} for writing ({e.strerror}: {why}); "
                          f"remove it (`chattr -i {lock}` first if it is immutable) and run the command again, or "
                          f"pick another {flag}") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):  # a fifo (O_NONBLOCK: opened without waiting for a reader)
        os.close(fd)
        own_path(lock, f"the lock file of {named}")
        raise OutputError(f"{lock} (the lock file of {named}) is not a plain file; remove it and run the "
                          f"command again")
    return fd


def _holder(fd: int) -> dict:
    os.lseek(fd, 0, os.SEEK_SET)
    try:
        record = json.loads(os.read(fd, 65536) or b"{}")
    except ValueError:
        return {}
    return record if isinstance(record, dict) else {}


def _alive(pid: Any) -> bool:
    try:
        os.kill(int(pid), 0)
    except (ProcessLookupError, ValueError, TypeError):
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def lock_folder(path: str | os.PathLike, command: str, flag: str = "--out", *, shown: str | None = None,
                named: str | None = None) -> FolderLock:
    """Hold `path` (created when missing) as the one folder `liv <command>` writes, until `release()` or
    the process ends (a kill -9 included: the kernel drops the flock). A second writer, of any command,
    is refused at once with the holder's pid and command; a lock left by a dead process is taken over
    with a line that says so. Taking a folder this process holds already just counts up. `shown`: how
    messages name the folder (default "FLAG PATH"); `named`: how a refusal of its lock file names it
    (default "FLAG PATH": a folder the command names itself says what it is, "the parts folder of ...")."""
    import errno
    import fcntl

    folder = writable_dir(path, flag).resolve()
    if folder in _held:
        if _same_file(folder / LOCK, _held[folder].fd):
            _held[folder].count += 1
            return _held[folder]
        _held.pop(folder)  # the folder was removed and made anew: that old hold guards nothing
    while True:
        fd = _open_lock(folder / LOCK, flag, named or f"{flag} {path}")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):  # no locks on this file system (NFS without lockd)
                os.close(fd)
                raise OutputError(f"{flag} {path}: cannot lock {LOCK} there ({e.strerror}); this file system gives "
                                  f"no locks, so pick a folder on a local disk") from None
            holder = _holder(fd)
            os.close(fd)
            who = (f"pid {holder.get('pid', '?')} (`liv {holder.get('command', '?')}`, started "
                   f"{holder.get('started', '?')})") if holder else "another process"
            raise FolderBusy(f"{shown or f'{flag} {path}'} is being written by {who}; wait for it to finish, or "
                             f"pick another {flag} (one writer per folder)") from None
        if _same_file(folder / LOCK, fd):  # else a holder released (and unlinked) it meanwhile: lock the new file
            break
        os.close(fd)
    try:
        return _take(fd, folder, path, command)
    except BaseException:
        os.close(fd)  # a record that cannot be written (a full disk): the lock goes with the descriptor
        raise


def _take(fd: int, folder: Path, path: str | os.PathLike, command: str) -> FolderLock:
    import sys
    import time

    previous = _holder(fd)
    if previous.get("pid") is not None and int(previous.get("pid", -1)) != os.getpid():
        state = "no longer running" if not _alive(previous["pid"]) else "its lock released"
        log.info("%s: taking over the lock left by pid %s (`liv %s`, started %s), %s", path, previous["pid"],
                 previous.get("command", "?"), previous.get("started", "?"), state)
    record = {"pid": os.getpid(), "command": command, "argv": sys.argv[1:],
              "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    with naming_disk_full(folder / LOCK):
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
    _held[folder] = lock = FolderLock(folder, fd)
    return lock


def release_folders() -> None:
    """Release every folder this process holds (the end of a command run in-process)."""
    for lock in list(_held.values()):
        lock.count = 1
        lock.release()


def is_inside(path: Path, folder: Path) -> bool:
    """`path` is `folder` or lies somewhere under it (links resolved)."""
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


LEROBOT_INFO = "meta/info.json"
"""A LeRobot dataset's index, by which its root is known (`data.detect_format`)."""

MANIFEST_COLUMNS = ("directory", "text", "num_frames")
"""The columns of a LIV manifest.csv (`data.folders.ManifestDataset`: a test keeps the two alike)."""

EPIC_COLUMNS = ("narration", "start_frame", "stop_frame", "participant_id", "video_id")
"""The columns of an EPIC-KITCHENS annotation CSV (`data.folders.EPIC_COLUMNS`: a test keeps the two alike)."""

_INDEX_BYTES = 64 * 2**20
"""How much of an index file `dataset_root` reads to find a file in it: an index that does not name it
there owns its whole folder (one that large is a dataset's; the check stays bounded)."""

_CUT = object()  # `_index_lines`'s last item when the budget ran out before the file did


def _index_lines(path: Path) -> Iterator[Any]:
    """The lines of an index file, at most _INDEX_BYTES of them (then _CUT); none when it is no regular
    file (opening a fifo would wait for a writer). Undecodable bytes are replaced: garbage matches nothing."""
    if not path.is_file():
        return
    budget = _INDEX_BYTES
    with open(path, encoding="utf-8", errors="replace", newline="") as f:
        while budget > 0:
            line = f.readline(min(budget, 2**20))  # (a line is cut at 1 MiB: an index's lines are short)
            if not line:
                return
            budget -= len(line)
            yield line
    yield _CUT


def _names(folder: Path, rel: Path, named: str) -> bool:
    """`rel` (the file's path under `folder`) is `named` (a path the index gives, relative to `folder` or
    absolute) or lies under it."""
    named_path = Path(os.path.normpath(named if os.path.isabs(named) else folder / named))
    path = folder / rel
    return path == named_path or named_path in path.parents


def _csv_index(index: Path, rel: Path, columns: tuple[str, ...], member: Callable[[dict], bool]) -> bool | None:
    """A CSV index at `index`: None when its header lacks `columns` (no dataset's), else whether a row
    names the file (`member(row)`), or the index is too long to tell (True)."""
    import csv

    lines = _index_lines(index)
    header = next(lines, None)
    if not isinstance(header, str):
        return None
    names = next(csv.reader([header]), [])
    if not set(columns) <= set(names):
        return None
    rows = []
    for line in lines:
        if line is _CUT:
            return True
        rows.append(line)
        if len(rows) == 4096:
            if any(member(r) for r in csv.DictReader(rows, fieldnames=names)):
                return True
            rows = []
    return any(member(r) for r in csv.DictReader(rows, fieldnames=names))


def _jsonl_index(index: Path, folder: Path, rel: Path) -> bool | None:
    """A plain-videos annotations file at `index`: None when its first line is no JSON object with a
    `video` (no dataset's), else whether a line's video is `rel`, or the index is too long to tell (True)."""
    first = True
    for line in _index_lines(index):
        if line is _CUT:
            return True
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError:
            row = None
        if not (isinstance(row, dict) and isinstance(row.get("video"), str)):
            if first:
                return None
            continue  # (a damaged line further on: the reader names it; the rest still names files)
        first = False
        if _names(folder, rel, row["video"]):
            return True
    return None if first else False


def _dataset_at(folder: Path, path: Path) -> bool | None:
    """Whether `path` (resolved, at or under `folder`) belongs to a dataset rooted at `folder`: True;
    False when `folder` is a dataset's root whose index does not name it; None when `folder` is no
    dataset's root. Recognised as the readers recognise their formats, from the index alone (no video
    is opened): `meta/info.json` (LeRobot: everything under its root is its own, a damaged info.json
    too), `manifest.csv` with the manifest's columns (its frame folders), `annotations.jsonl` or the
    given .jsonl of plain videos (its videos), one EPIC annotation CSV (its participants' folders and
    videos). The dataset itself and its index file are its own."""
    if (folder / LEROBOT_INFO).is_file():
        return True
    rel = path.relative_to(folder)

    def frames(row: dict) -> bool:  # a manifest row's frame folder
        return _names(folder, rel, row["directory"] or "\0")

    def epic(row: dict) -> bool:  # an EPIC row's participant folder (frames, videos) or <root>/<video id>.mp4
        return bool(rel.parts) and (rel.parts[0] == row["participant_id"]
                                    or (len(rel.parts) == 1 and path.stem == row["video_id"]))

    given = [path] if path.parent == folder and path.suffix == ".jsonl" else []  # (--data DS/clips.jsonl)
    indexes: list[tuple[Path, Callable[[Path], bool | None]]] = [
        (folder / "manifest.csv", lambda index: _csv_index(index, rel, MANIFEST_COLUMNS, frames)),
        *[(index, lambda index: _jsonl_index(index, folder, rel)) for index in [folder / "annotations.jsonl", *given]],
        *[(index, lambda index: _csv_index(index, rel, EPIC_COLUMNS, epic))
          for index in sorted(folder.glob("*.csv")) if index.name != "manifest.csv"]]
    found = []
    for index, names in indexes:
        try:
            named = names(index)
        except Exception as e:  # a broken index (csv.Error, a bad line): no dataset's, never a crash here
            log.debug("%s: not read as a dataset index (%s)", index, e)
            continue
        if named is not None:
            found.append(named or rel == Path(".") or path == index)
    return any(found) if found else None


def dataset_root(path: str | os.PathLike) -> Path | None:
    """The dataset `path` belongs to (the dataset itself, its index, a video or frame folder it names):
    the nearest folder at or above it that the readers would open as a dataset (`_dataset_at`), links
    resolved; None when that first dataset found does not name `path`, or when there is none. Cheap
    (index files only, a bounded part of each) and never raising: what cannot be read is no dataset."""
    try:
        path = Path(path).resolve()
        folders = ([path] if path.is_dir() else []) + list(path.parents)
    except (OSError, RuntimeError):  # (a link loop)
        return None
    for folder in folders:
        try:
            found = _dataset_at(folder, path)
        except OSError:  # a folder that cannot be listed: no dataset this command can read there
            continue
        if found is not None:
            return folder if found else None
    return None


def refuse_inputs(path: str | os.PathLike, inputs: Iterable, command: str, flag: str = "--out", *,
                  default: bool = False) -> None:
    """Refuse an output `path` that is one of `inputs` (what the command reads: files, folders, a model
    folder; `runs.input_paths` names a ModelSpec's), lies inside one of them, or lies inside the dataset
    an input belongs to (`dataset_root`: a page beside a dataset's video, a folder under its videos/),
    links resolved: no output goes into what is read. `default`: `path` is the command's own choice, which
    the message says (the user names another place)."""
    out = Path(path)
    named = f"{flag} {path}" + (f" (the default {flag})" if default else "")
    elsewhere = f"give {flag} elsewhere" if default else "write it elsewhere"
    for given in inputs:
        if given is None or not Path(given).exists():
            continue
        given = Path(given)
        if given.is_dir() and is_inside(out, given):
            raise OutputError(f"{named} lies inside {given}, which `liv {command}` reads; {elsewhere} (no command "
                              f"writes into its own input)")
        if not given.is_dir() and out.resolve() == given.resolve():
            raise OutputError(f"{named} is {given}, which `liv {command}` reads; writing it would destroy the input: "
                              f"pick another {flag}")
        root = dataset_root(given)
        if root is not None and is_inside(out, root):
            raise OutputError(f"{named} lies inside the dataset {root}, which {given} belongs to and `liv {command}` "
                              f"reads; give {flag} elsewhere (no command writes into a dataset it reads)")


PARQUET_MARK = b"open_liv"
"""The schema-metadata key of every parquet file open-liv writes at a user's path (`liv relabel --out`)."""

HTML_MARK = "<meta name='generator' content='open-liv'>"
"""The tag in the head of every page open-liv writes (`liv report`)."""

OLD_PAGE = (b"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>",
            b"JSON.parse(document.getElementById('report-data').textContent)", b"</script></body></html>")
"""How a page `liv report` wrote before HTML_MARK is known: its first bytes, and in its last _PAGE_TAIL
bytes the player script that reads the page's data block (the script that closes every page)."""

_PAGE_TAIL = 65536


def written_here(path: str | os.PathLike) -> bool:
    """`path` is a plain file that carries the mark open-liv leaves in what it writes at a user's path:
    PARQUET_MARK in a parquet file's schema, HTML_MARK in a page's head (or, on a page written before the
    mark, OLD_PAGE's beginning and end), the model format in a model's config.json or weights. Read
    without following a link, a bounded part of each file; anything unreadable is not open-liv's."""
    path = Path(path)
    if found_at(path) != "a file":
        return False
    suffix = path.suffix.lower()
    try:
        if suffix == ".parquet":
            import pyarrow.parquet as pq

            return PARQUET_MARK in (pq.read_schema(path).metadata or {})
        if suffix in (".html", ".htm"):
            with open(path, "rb") as f:
                head = f.read(4096)
                if HTML_MARK.encode() in head:
                    return True
                if not head.startswith(OLD_PAGE[0]):
                    return False
                f.seek(max(0, os.fstat(f.fileno()).st_size - _PAGE_TAIL))  # (the data block, frames, sits before)
                tail = f.read(_PAGE_TAIL)
            return OLD_PAGE[1] in tail and tail.rstrip().endswith(OLD_PAGE[2])
        if suffix == ".safetensors":
            from safetensors import safe_open

            with safe_open(str(path), "np") as f:
                return "open_liv_arch" in (f.metadata() or {})
        if path.name == "config.json" and path.stat().st_size < 2**20:
            record = json.loads(path.read_text())
            return isinstance(record, dict) and record.get("format") == "open_liv"
    except Exception:  # not the format its name says (a foreign or a damaged file): not open-liv's
        return False
    return False


def check_replaceable(path: str | os.PathLike, flag: str = "--out", *, overwrite: bool = False) -> None:
    """Refuse to replace what is at `path`, an output file at a path the user gave, unless open-liv wrote
    it (`written_here`) or `overwrite` is given: no command replaces a file it did not write. A folder
    there is refused whatever `overwrite` says. The new file is renamed into place, so a link at `path`
    is replaced, never written through."""
    path = Path(path)
    there = found_at(path)
    if there == "nothing" or (there == "a file" and written_here(path)):
        return
    if there == "a folder":
        raise OutputError(f"{flag} {path} is a folder; give the file to write")
    if not overwrite:
        raise OutputError(f"{flag} {path} exists ({there}) and open-liv did not write it; `liv` replaces only "
                          f"files it wrote: pick another {flag}, or add --overwrite to replace it")


@contextlib.contextmanager
def claimed_folder(path: str | os.PathLike, command: str, flag: str = "--out", *, own_files: tuple[str, ...] = (),
                   inputs: tuple = (), check: Callable[[Path], None] | None = None,
                   shown: str | None = None, derived: str | None = None) -> Iterator[Path]:
    """`claim_folder` for the block (a library call's life, not the process's), locked first: a second
    writer while this one lives is told its pid, whatever the folder holds. Then `check(path)`, the
    command's own refusal of what the folder holds (a finished run, another run's parts), then the
    claim. `shown`: how a busy lock names the folder. `derived`: what the folder is when the command
    names it itself ("the parts folder of --out X"): a link there is refused (`own_path`), where the
    user's own --out may be one."""
    if derived is not None:
        own_path(path, derived, kind="folder")
    refuse_inputs(path, inputs, command, flag)
    with lock_folder(path, command, flag, shown=shown, named=derived and f"{derived}, {path}"):
        if check is not None:
            check(Path(path))
        claimed = claim_folder(path, command, flag, own_files=own_files)
        try:
            yield claimed
        finally:
            lock = _held.get(claimed.resolve())
            if lock is not None:
                lock.release()


def claim_folder(path: str | os.PathLike, command: str, flag: str = "--out", *,
                 own_files: tuple[str, ...] = (), inputs: tuple = ()) -> Path:
    """`path` as the output folder of `liv <command>`: created when missing, reused when that command made
    it. A folder another command made (its marker names it), or a non-empty one without a marker, is
    refused, so no command writes into another's folder or over files it did not make; the folder is
    locked for the command's life (`lock_folder`). `own_files`:
    files by which a folder this command wrote before markers existed is recognised (and adopted).
    `inputs`: the folders (or files) the command reads; the output may not lie inside one."""
    refuse_inputs(path, inputs, command, flag)
    path = writable_dir(path, flag)
    marker = path / MARKER
    entries = sorted(p.name for p in path.iterdir() if not p.name.startswith("."))  # not .gitkeep, .DS_Store
    if own_path(marker, f"the marker of {flag} {path}"):
        made_by = marker.read_text().strip() or "?"
        if made_by != command and entries:  # (a claimed folder that holds nothing yet is anyone's)
            raise OutputError(f"{flag} {path} was made by `liv {made_by}`; `liv {command}` writes only into a new "
                              f"folder or one of its own: pick another {flag}")
        if made_by == command:
            lock_folder(path, command, flag)
            return path
    elif entries and not (own_files and any((path / name).exists() for name in own_files)):
        shown = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
        raise OutputError(f"{flag} {path} is not empty ({shown}) and was not made by `liv {command}`; pick a new or "
                          f"empty folder (no command writes over files it did not make)")
    lock_folder(path, command, flag)  # held for the command's life (release_folders, or the process's end)
    atomic_write_text(marker, command + "\n")  # renamed into place: a link put there is replaced, not followed
    return path


_UMASK = os.umask(0o022)  # reading the umask means setting it: once, at import, and put straight back
os.umask(_UMASK)


def _umask() -> int:
    return _UMASK


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path in `path`'s folder to write (with any library: parquet, safetensors, torch.save);
    renamed onto `path` when the block ends, removed when it raises. A reader sees the old file or the
    new one, never a cut-short one."""
    path = Path(path)
    check_no_link_inside(path)
    tmp = path.with_name(f".{path.name}.tmp")  # one fixed name: a killed write's leftover is replaced, not piled up
    if found_at(tmp) != "a folder":  # a leftover, or a link put there: removed, so the writer makes its own file
        tmp.unlink(missing_ok=True)
    own_path(tmp, f"the temporary file of {path}")
    try:
        yield tmp
        own_path(tmp, f"the temporary file of {path}")  # (lchmod is not on Linux: the file must be its own)
        os.chmod(tmp, 0o666 & ~_umask())  # safetensors writes 0600; files follow the umask
        os.replace(tmp, path)
    finally:
        if found_at(tmp) != "a folder":
            Path(tmp).unlink(missing_ok=True)


def append_file(path: str | os.PathLike, what: str) -> Any:
    """`path` opened for appending text (created when missing) without following a link: a log a run
    adds to (metrics.jsonl). `what` names it in the refusal of a link or a folder there."""
    path = Path(path)
    check_no_link_inside(path)
    own_path(path, what)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666 & ~_umask())
    return os.fdopen(fd, "a")


def check_no_link_inside(path: str | os.PathLike) -> None:
    """Refuse to write `path` where a folder between it and the folder a command holds (`lock_folder`:
    its --out, which may itself be a link the user made) is a link: a `videos/` or `final/` linked
    elsewhere would lead the write out of the folder. A path in no held folder is the user's to place."""
    path = Path(path)
    if not _held:
        return
    between = []
    for folder in path.parents:
        try:
            if folder.resolve() in _held:
                break
        except (OSError, RuntimeError):
            return
        between.append(folder)
    else:
        return  # in no held folder
    for folder in between:
        if folder.is_symlink():
            raise OutputError(f"{folder} is {found_at(folder)}; open-liv makes this folder itself in the folder it "
                              f"writes and follows no link it did not make: remove it (rm {folder}) and run the "
                              f"command again")


class DiskFullError(OSError, RuntimeError):
    """An output not written for want of space (ENOSPC, EDQUOT); the message names the file (also in
    `path`) and what to do. An OSError (with the original errno) and a RuntimeError, so that the CLI
    prints it as one line."""

    path: Path | None = None


_DISK_FULL_TEXTS = ("no space left on device", "disk quota exceeded")  # pyarrow raises OSError without an errno


def is_disk_full(error: BaseException) -> bool:
    """`error` says the disk (or the user's quota) is full: by its errno, or by its words."""
    import errno

    return isinstance(error, OSError) and (error.errno in (errno.ENOSPC, errno.EDQUOT)
                                           or any(t in str(error).lower() for t in _DISK_FULL_TEXTS))


@contextlib.contextmanager
def naming_disk_full(path: str | os.PathLike, then: str = "free some space and run the command again "
                                                         "(finished work is kept)") -> Iterator[None]:
    """Inside the block, a full disk or quota becomes a DiskFullError naming `path` and `then` (what to
    do), not the writing library's words; write through `atomic_path`, so that no cut-short file is left."""
    import errno

    try:
        yield
    except OSError as e:
        if isinstance(e, DiskFullError) or not is_disk_full(e):
            raise
        what = "the disk quota is exceeded" if e.errno == errno.EDQUOT else "the disk is full"
        full = DiskFullError(f"{path}: {what} ({e.strerror or e}) while writing it; nothing cut short was left: "
                             f"{then}")
        full.errno, full.path = e.errno or errno.ENOSPC, Path(path)  # (strerror stays unset: it would replace
        raise full from e                                            # the message in str())


@contextlib.contextmanager
def output_file(path: str | os.PathLike) -> Iterator[Path]:
    """`atomic_path` that also names a full disk (`naming_disk_full`): a temporary path to write `path`
    with any library, renamed onto it when complete. The temporary name ends in ".tmp": give writers the
    format."""
    with naming_disk_full(path), atomic_path(path) as tmp:
        yield tmp


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write `text` to `path` atomically (see `output_file`)."""
    with output_file(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def atomic_write_json(path: str | os.PathLike, record: Any, *, indent: int | None = 2) -> Path:
    """Write `record` as JSON (one line with `indent=None`) to `path` atomically."""
    return atomic_write_text(path, json.dumps(record, indent=indent) + "\n")


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike, *, replace: bool = False) -> Iterator[Path]:
    """A temporary folder beside `path` to fill; renamed to `path` when the block ends, removed when it
    raises (a half-built folder is never seen under the final name). An empty folder at `path` is
    replaced; a full one only with `replace` (a cache rebuilt whole)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    own_path(path, "the folder to write", kind="folder")  # the user's own path, but it is replaced whole: no link
    if found_at(tmp) == "a folder":  # left by a killed run
        shutil.rmtree(tmp)
    elif found_at(tmp) != "nothing":  # a link (or a file) put at the temporary name: removed, never followed
        tmp.unlink()
    tmp.mkdir(parents=True)
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # a folder follows the umask (mkdir's mode is masked already)
        if path.is_dir() and (replace or not any(path.iterdir())):
            shutil.rmtree(path)
        try:
            os.replace(tmp, path)
        except OSError as e:
            if not path.exists():
                raise
            raise FileExistsError(f"{path} appeared while this command built it (another command wrote it "
                                  f"meanwhile); it is left as it is and this copy is discarded: pick another "
                                  f"folder") from e
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class SettingsMismatch(ValueError):
    """A folder holds work done with other settings; `.differ` names the settings that differ."""

    def __init__(self, message: str, differ: list[str], saved: dict):
        super().__init__(message)
        self.differ, self.saved = differ, saved


def read_settings(path: str | os.PathLike) -> dict | None:
    """The settings record at `path`, None when there is none; a cut-short one is named."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        saved = json.loads(path.read_text())
    except ValueError:
        raise ValueError(f"{path}: unreadable (cut short?), so the work beside it cannot be matched to these "
                         f"settings; remove {path.parent} to start over, or pick another folder") from None
    if not isinstance(saved, dict):
        raise ValueError(f"{path}: not a settings record; remove {path.parent} to start over, or pick another folder")
    return saved


def _shown(value: Any) -> bool:
    return isinstance(value, (bool, int, float, str, type(None))) and len(repr(value)) <= 40


def mismatch_message(folder: str | os.PathLike, holds: str, saved: dict, settings: dict, remedy: str) -> str:
    """"FOLDER holds HOLDS with other settings (...); REMEDY", naming each setting that differs (with
    both values where they are short)."""
    differ = sorted(k for k in set(settings) | set(saved) if saved.get(k) != settings.get(k))
    parts = [f"{k} {saved.get(k)!r} there vs {settings.get(k)!r} now"
             if _shown(saved.get(k)) and _shown(settings.get(k))
             else k for k in differ]
    named = ", ".join(parts) + (" differ" if all(p in differ for p in parts) else "")
    return f"{folder} holds {holds} with other settings ({named}); {remedy}"


def check_settings(path: str | os.PathLike, settings: dict, *, holds: str, remedy: str,
                   hint: Callable[[list[str], dict], str] | None = None, write: bool = True) -> bool:
    """Compare `settings` (JSON-able) with the record a previous run left at `path` and write it when
    there is none (`write`). Returns True when a record was found (the folder continues that work).
    Other settings raise SettingsMismatch naming each setting that differs (`mismatch_message`), plus
    `hint(differ, saved)`."""
    path = Path(path)
    saved = read_settings(path)
    if saved is not None and saved != settings:
        differ = sorted(k for k in set(settings) | set(saved) if saved.get(k) != settings.get(k))
        message = mismatch_message(path.parent, holds, saved, settings, remedy) + (hint(differ, saved) if hint else "")
        raise SettingsMismatch(message, differ, saved)
    if saved is None and write:
        atomic_write_json(path, settings)
    return saved is not None


# One process pool for simulator work: spawned processes (no GL state inherited from the parent), each
# with its share of the cores, an optional per-process initialiser, and progress reported to the parent.
_progress_queue = None


def _init_process(threads: int | None, queue, initializer, initargs) -> None:
    global _progress_queue
    _progress_queue = queue
    if threads:
        import torch

        torch.set_num_threads(threads)
    if initializer is not None:
        initializer(*initargs)


def report_progress(n: int = 1) -> None:
    """From work run by `map_in_processes`: `n` more units done (its `on_progress` hears it)."""
    if callable(_progress_queue):
        _progress_queue(n)
    elif _progress_queue is not None:
        _progress_queue.put(n)


def map_in_processes(fn: Callable, items: Iterable, *, workers: int = 1, initializer: Callable | None = None,
                     initargs: tuple = (), ordered: bool = True, threads: int | None = None,
                     on_progress: Callable[[int], None] | None = None) -> Iterator:
    """`fn(item)` for every item, yielded in order (`ordered`) or as each finishes. With workers > 1 in
    spawned processes, each running `initializer(*initargs)` once and using `threads` torch threads
    (default: cores / workers; 0: left as they are, for work that runs no torch: setting them changes
    MuJoCo's first rendered frames by a few pixel levels); with workers == 1 here, in this process,
    threads untouched. A worker's error is raised here. `on_progress(n)` hears every
    `report_progress(n)` of the work."""
    global _progress_queue
    items = list(items)
    if not items:
        return
    workers = max(1, min(workers, len(items)))
    if workers == 1:
        saved = _progress_queue
        _init_process(None, on_progress, initializer, initargs)
        try:
            for item in items:
                yield fn(item)
        finally:
            _progress_queue = saved
        return
    import multiprocessing as mp
    import queue as queue_module

    ctx = mp.get_context("spawn")
    if threads is None:
        threads = max(1, (os.cpu_count() or 1) // workers)
    queue = ctx.Queue() if on_progress is not None else None

    def drain(timeout: float | None) -> None:
        if queue is None or on_progress is None:
            return
        try:
            on_progress(queue.get(timeout=timeout) if timeout else queue.get_nowait())
            while True:
                on_progress(queue.get_nowait())
        except queue_module.Empty:
            pass

    with ctx.Pool(workers, initializer=_init_process, initargs=(threads, queue, initializer, initargs)) as pool:
        if ordered:
            pending = [pool.apply_async(fn, (item,)) for item in items]
            for job in pending:
                while not job.ready():
                    drain(0.2) if queue is not None else job.wait(0.2)
                drain(None)
                yield job.get()  # re-raises a worker's error here
        else:
            for result in pool.imap_unordered(fn, items):
                drain(None)
                yield result
        drain(None)


def literal(value: Any) -> str:
    """`value` as text inside a SettingError template (its braces doubled, so str.format keeps them)."""
    return str(value).replace("{", "{{").replace("}", "}}")


class SettingError(ValueError):
    """A problem with named settings of a config. `str()` names them as settings (`steps must be >= 1`);
    `with_flags()` names each by its command-line flag (`--steps must be >= 1`), as the CLI shows it.
    `template` has one `{}` per entry of `settings`; an entry that is a list names several."""

    def __init__(self, template: str, *settings: str | list[str] | tuple[str, ...]):
        self.template, self.settings = template, settings
        super().__init__(self._format(lambda name: name))

    def _format(self, name: Callable[[str], str]) -> str:
        return self.template.format(*(", ".join(map(name, s)) if isinstance(s, (list, tuple)) else name(s)
                                      for s in self.settings))

    def with_flags(self, flag: Callable[[str], str] | None = None) -> str:
        return self._format(flag or (lambda name: "--" + name.replace("_", "-")))


def check_text_goal(text: str | None, setting: str = "text") -> None:
    """A text goal, when given, has words: an empty or blank one is a SettingError naming `setting`."""
    if text is not None and not text.strip():
        raise SettingError("{} is empty; the goal needs words (or leave it out for the task's own instruction "
                           "where there is one)", setting)


class SettingFileExists(SettingError, FileExistsError):
    """A setting names a file or folder that is there and may not be used so (a run folder that holds a
    run already); a FileExistsError too, for callers that catch that."""


class SettingFileMissing(SettingError, FileNotFoundError):
    """A setting names a file or folder that is not there (a run to resume); a FileNotFoundError too."""


def resume_with(saved, given: dict[str, Any], resumable: Iterable[str], *, run: str | os.PathLike):
    """The one resume rule: a resumed job keeps its own settings (`saved`, a run's config), except
    those in `resumable`, which `given` may change. Any other given setting raises a SettingError
    naming it, so nothing the user asked for is silently ignored."""
    import dataclasses

    resumable = tuple(resumable)
    refused = sorted(set(given) - set(resumable))
    if refused:
        raise SettingError("{} " + literal(run) + " continues that run with its own settings; these cannot change on "
                           "resume: {} (allowed: {}); start a new run to change them", "resume", refused,
                           list(resumable))
    return dataclasses.replace(saved, **given)


def apply_preset(preset, given: dict[str, Any]):
    """A named preset (a config instance) with the settings the user gave on top: presets fill in what
    was not given, never what was."""
    import copy
    import dataclasses

    return dataclasses.replace(copy.deepcopy(preset), **given)
