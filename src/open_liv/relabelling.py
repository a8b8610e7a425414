"""Relabelling: per-transition LIV rewards for a whole dataset or replay buffer, streamed to parquet.

A transition is frame t -> t+1 of one episode; its reward is S(t+1, goal) - S(t, goal) (in value units,
divided by 1 - gamma; `reward.REWARD_CONVENTION`), null on each episode's last frame, whose next frame
belongs to no transition. The goal is each episode's own instruction (`text_from_task`), one text, or
one goal image for everything.

Sources: anything `open_dataset` reads, or a replay buffer `.npz` with
- `obs`: (N,H,W,3) or (N,3,H,W) uint8 frames, the rows of each episode contiguous and in time order;
- `episode`: (N,) integer episode ids (a new id, or a change of id, starts an episode);
- `task`: (N,) strings, the instruction of each row (needed with `text_from_task`).
An `.npz` saved without compression (`np.savez`) is memory-mapped, so its size does not matter;
a compressed one (`np.savez_compressed`) is read into memory whole.

Work runs in chunks of frames, written as parquet parts under OUT.parts/ as each finishes, so a
killed run resumes where it stopped; the parts are joined into OUT at the end. Memory stays bounded
by a chunk of frames. Columns: a LeRobot dataset's own keys (index, episode_index, frame_index) and
LeRobot's reward name `next.reward`, so the file joins on `index`; other sources episode, frame,
row (npz only) and reward. Every file carries a `text` column (the goal text of each row) and its
settings as JSON under the schema metadata key `open_liv` (`reward_metadata` reads it): the
convention, units, gamma, goal, model fingerprint and source. With `into`, a LeRobot source is also
written as a new dataset of its own version with `next.reward` as a feature (`write_rewarded_dataset`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Literal, Optional

import numpy as np

from .flags import Model, Read, optional_flags
from .jobs import (
    SettingError,
    atomic_folder,
    check_settings,
    check_text_goal,
    claimed_folder,
    is_inside,
    literal,
    lock_folder,
    naming_disk_full,
    output_file,
    writable_dir,
)
from .modelspec import ModelSpec
from .readoptions import ReadOptions
from .reward import DEFAULT_BATCH, encode_frames, inference

CHUNK_FRAMES = 1024  # frames of one episode per chunk, and of consecutive chunks encoded together
PART_FRAMES = 16384  # frames per parquet part (the unit of resumption)
_MANIFEST = "manifest.json"
METADATA_KEY = b"open_liv"
IMAGE_GOAL = "\x00image"  # the goal key of an image goal (no text is this)
LAST_FRAME = {"zero": "next.reward 0 on each episode's last frame (no transition starts there), next.done True",
              "nan": "next.reward NaN on each episode's last frame, as open-liv wrote before (LeRobot's checker "
                     "fails NaN)"}
log = logging.getLogger("open_liv")



def reward_metadata(path: str | os.PathLike) -> dict:
    """The settings a relabelled parquet (or a rewarded dataset's data file) records: convention,
    units, gamma, goal, model, source."""
    import pyarrow.parquet as pq

    meta = pq.read_schema(path).metadata or {}
    if METADATA_KEY not in meta:
        raise ValueError(f"{path}: no open-liv reward metadata (not written by liv relabel)")
    return json.loads(meta[METADATA_KEY])


@dataclass(frozen=True)
class Chunk:
    """Frames [start, stop) of one episode (stop may be one past the rewards' range: the next frame)."""

    episode: int
    start: int
    stop: int
    length: int  # the episode's length


class ReplayBuffer:
    """A replay-buffer `.npz` (obs, episode, task) as episodes of contiguous rows."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        try:
            with zipfile.ZipFile(self.path) as archive:
                names = {Path(n).stem for n in archive.namelist()}
        except (zipfile.BadZipFile, OSError) as e:
            raise ValueError(f"{self.path}: not a readable .npz ({e})") from e
        missing = {"obs", "episode"} - names
        if missing:
            raise SettingError(literal(self.path) + ": a replay buffer needs arrays obs and episode (and task "
                               "for {}); missing " + literal(sorted(missing)) + ", has " + literal(sorted(names)),
                               "text_from_task")
        self.obs = _open_member(self.path, "obs")
        if self.obs.ndim != 4 or self.obs.dtype != np.uint8 or 3 not in (self.obs.shape[1], self.obs.shape[3]):
            raise ValueError(f"{self.path}: obs must be uint8 (N,H,W,3) or (N,3,H,W) frames; got {self.obs.dtype} "
                             f"{self.obs.shape}")
        ids = np.asarray(_open_member(self.path, "episode"))
        if ids.shape != (len(self.obs),):
            raise ValueError(f"{self.path}: episode must hold one id per row of obs ({len(self.obs)}); got shape "
                             f"{ids.shape}")
        try:
            self.tasks = np.asarray(_open_member(self.path, "task")).astype(str) if "task" in names else None
        except ValueError as e:  # an object array: refused unread (unpickling it could run code)
            raise ValueError(f"{self.path}: task must be a string array (np.array(tasks, dtype=str)); this one "
                             f"is {e}") from None
        if self.tasks is not None and self.tasks.shape != (len(self.obs),):
            raise ValueError(f"{self.path}: task must hold one string per row of obs ({len(self.obs)}); got shape "
                             f"{self.tasks.shape}")
        starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
        seen, again = set(), None
        for start in starts:
            if int(ids[start]) in seen:
                again = start
                break
            seen.add(int(ids[start]))
        if again is not None:
            raise ValueError(f"{self.path}: episode id {ids[again]} comes back at row {again} after other episodes: "
                             f"each episode's rows must be contiguous and in time order (sort the buffer by "
                             f"episode, keeping each episode's order)")
        self.starts = starts
        self.lengths = np.diff(np.r_[starts, len(ids)])
        self.ids = ids[starts]

    def __len__(self) -> int:
        return len(self.starts)

    def text(self, episode: int) -> str:
        if self.tasks is None:
            raise SettingError(literal(self.path) + ": no task array, so there is no instruction per episode; "
                               "pass {}", "text")
        start, stop = self.starts[episode], self.starts[episode] + self.lengths[episode]
        texts = set(self.tasks[start:stop])
        if len(texts) != 1:
            raise ValueError(f"{self.path}: episode {self.ids[episode]} (rows {start}..{stop - 1}) has "
                             f"{len(texts)} different tasks; one instruction per episode is needed")
        return texts.pop()

    def frames(self, episode: int, start: int, stop: int) -> np.ndarray:
        first = self.starts[episode]
        return np.ascontiguousarray(self.obs[first + start:first + stop])


def _open_member(path: Path, name: str) -> np.ndarray:
    """One array of an .npz: memory-mapped when stored uncompressed, else read whole."""
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(f"{name}.npy")
        if info.compress_type == zipfile.ZIP_STORED:
            with open(path, "rb") as f:  # the local header's own name/extra lengths give the data offset
                f.seek(info.header_offset + 26)
                name_len, extra_len = np.frombuffer(f.read(4), "<u2")
                f.seek(info.header_offset + 30 + int(name_len) + int(extra_len))
                version = np.lib.format.read_magic(f)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, fortran, dtype = read_header(f)
                if not dtype.hasobject:
                    return np.memmap(path, dtype=dtype, mode="r", shape=shape, offset=f.tell(),
                                     order="F" if fortran else "C")
        with archive.open(info) as member:
            return np.lib.format.read_array(member, allow_pickle=False)


class DatasetSource:
    """A dataset as relabelling reads it: episode lengths, global frame indices, texts and frame ranges."""

    def __init__(self, dataset):
        self.dataset = dataset
        self.lengths = [ep.length for ep in dataset.episodes]
        self.ids = [ep.index for ep in dataset.episodes]
        self.starts = None
        self.lerobot = str(getattr(dataset, "format", "")).startswith("lerobot")
        offsets = np.r_[0, np.cumsum(self.lengths)]
        # the dataset's own global frame index where it has one (LeRobot's `index`), else the running count
        self.index = [np.asarray(ep.fields["index"], np.int64) if "index" in ep.fields
                      else np.arange(offsets[k], offsets[k + 1]) for k, ep in enumerate(dataset.episodes)]

    def text(self, episode: int) -> str:
        return self.dataset.episodes[episode].text

    def frames(self, episode: int, start: int, stop: int) -> np.ndarray:
        return self.dataset.read_frames(self.dataset.episodes[episode].index, range(start, stop))


def chunk_episodes(lengths, chunk_frames: int | None = None) -> list[Chunk]:
    """The chunks of every episode in order; each reads one frame past its rewards (but the last)."""
    chunk_frames = chunk_frames or CHUNK_FRAMES
    chunks = []
    for episode, length in enumerate(lengths):
        if int(length) == 0:  # no frame, no transition: nothing to write
            continue
        for start in range(0, max(int(length) - 1, 1), chunk_frames):
            chunks.append(Chunk(episode, start, min(start + chunk_frames + 1, int(length)), int(length)))
    return chunks


def _rows(chunk: Chunk) -> int:
    """Output rows of a chunk: one per transition, plus the null of the episode's last frame."""
    return chunk.stop - chunk.start - (0 if chunk.stop == chunk.length else 1)


def output_parts(chunks: list[Chunk]) -> list[list[Chunk]]:
    """The chunks cut into output parts of about PART_FRAMES rows (one parquet file each while running)."""
    parts, current, count = [], [], 0
    for chunk in chunks:
        current.append(chunk)
        count += _rows(chunk)
        if count >= PART_FRAMES:
            parts.append(current)
            current, count = [], 0
    if current:
        parts.append(current)
    return parts


def batch_groups(chunks: list[Chunk]) -> Iterator[list[Chunk]]:
    """Consecutive chunks of about CHUNK_FRAMES frames together: short episodes share full batches."""
    group, count = [], 0
    for chunk in chunks:
        group.append(chunk)
        count += chunk.stop - chunk.start
        if count >= CHUNK_FRAMES:
            yield group
            group, count = [], 0
    if group:
        yield group


def _values(model, reader, group: list[Chunk], goals: dict, keys: list[str], batch_size: int) -> list[np.ndarray]:
    """S(frame, goal) of every frame of each chunk of `group`, encoded as one stream of batches
    (chunks of another frame size are encoded on their own)."""
    frames = [reader.frames(c.episode, c.start, c.stop) for c in group]
    with inference(model):
        if len({f.shape[1:] for f in frames}) == 1:
            embeddings = encode_frames(model, np.concatenate(frames), batch_size).split([len(f) for f in frames])
        else:
            embeddings = [encode_frames(model, f, batch_size) for f in frames]
        return [model.similarity(z, goals[keys[c.episode]]).cpu().numpy() for c, z in zip(group, embeddings)]


def _fingerprint(model, source_path: Path, reader, texts: list[str], **settings) -> dict:
    """What the parts depend on: a resumed run must match it exactly."""
    from .modelspec import model_fingerprint
    from .policy.embeddings import dataset_signature

    identity = model_fingerprint(model)

    stat = source_path.stat() if source_path.is_file() else None
    episodes = hashlib.sha256(json.dumps([[int(n) for n in reader.lengths], texts]).encode()).hexdigest()[:24]
    # a dataset's content, not only its shape: every file's size and time (one of the same shape swapped in differs)
    files = None if isinstance(reader, ReplayBuffer) else dataset_signature(reader.dataset)["files"]
    return {"source": str(source_path.resolve()), "source_size": stat.st_size if stat else None,
            "source_mtime": stat.st_mtime if stat else None, "source_files": files, "episodes": episodes,
            # parts of one file come from one numeric path: backends and precisions differ in the 3rd decimal
            "weights": identity["weights"], "precision": identity["precision"], "autocast": str(identity["autocast"]),
            "backend": identity["backend"],
            "chunk_frames": CHUNK_FRAMES, "part_frames": PART_FRAMES, **settings}


def relabel_dataset(model, source: str | os.PathLike | Any, out: str | os.PathLike | None = None, *,
                    into: str | os.PathLike | None = None, text: str | None = None, text_from_task: bool = False,
                    goal_image: Any = None, goal_image_path: str | os.PathLike | None = None,
                    units: str = "similarity", batch_size: int = DEFAULT_BATCH, progress: bool = True,
                    camera: str | None = None, frame_offset: int = 0, last_frame: str = "zero",
                    link_videos: bool = False) -> dict:
    """Per-transition rewards of every episode of `source` (a dataset path or object, or a replay-buffer
    .npz), scored by `model` (a loaded model, or a `ModelSpec`, loaded once the settings are checked),
    toward its own instruction (`text_from_task`), one `text` or one `goal_image` (uint8 H,W,3),
    written to the parquet file `out` and/or, for a LeRobot source, as a new dataset `into`
    (`write_rewarded_dataset`: `last_frame` and `link_videos` as there).

    Resumes a killed run of the same settings; refuses to mix parts of other settings, and a second
    run on the same output while one is running (the parts folder is locked).
    Returns {"frames", "transitions", "episodes", "seconds", "file", "dataset", "videos"}.
    """
    with contextlib.ExitStack() as hold:
        return _relabel(model, source, out, into, text, text_from_task, goal_image, goal_image_path, units,
                        batch_size, progress, camera, frame_offset, last_frame, link_videos, hold)


def _relabel(model, source, out, into, text, text_from_task, goal_image, goal_image_path, units, batch_size,
             progress, camera, frame_offset, last_frame, link_videos, hold: contextlib.ExitStack) -> dict:
    import pyarrow as pa
    import pyarrow.parquet as pq
    from tqdm.auto import tqdm

    from .reward import REWARD_CONVENTION

    if sum([text_from_task, text is not None, goal_image is not None]) != 1:
        raise SettingError("give one goal: {} (each episode's instruction), {} (one text for every episode) or "
                           "{} (one goal image)", "text_from_task", "text", "goal_image")
    check_text_goal(text)
    if units not in ("similarity", "value"):
        raise ValueError(f"units must be 'similarity' or 'value'; got {units!r}")
    if last_frame not in LAST_FRAME:
        raise SettingError("{} must be one of " + ", ".join(LAST_FRAME) + "; got " + literal(repr(last_frame)),
                           "last_frame")
    given = [name for name, on in (("last_frame", last_frame != "zero"), ("link_videos", link_videos)) if on]
    if into is None and given:
        raise SettingError("{} shape" + ("s" if len(given) == 1 else "") + " the dataset {} writes; the {} file marks "
                           "each last frame with null and has no videos", given, "into", "out")
    if batch_size < 1:
        raise SettingError("{} must be >= 1; got " + literal(batch_size), "batch_size")
    if out is None and into is None:
        raise SettingError("give where to write: {} FILE.parquet, {} NEW_DATASET, or both", "out", "into")
    if out is not None:
        out = Path(out)
        if out.suffix != ".parquet":
            raise SettingError("{} " + literal(out) + ": give a .parquet file to write", "out")
        if out.is_dir():
            raise SettingError("{} " + literal(out) + " is a folder; give the .parquet file to write", "out")
    if isinstance(source, (str, os.PathLike)) and Path(source).suffix == ".npz":
        reader, source_path, is_buffer = ReplayBuffer(source), Path(source), True
    else:
        from .data import open_dataset

        dataset = open_dataset(source, camera=camera, frame_offset=frame_offset) if isinstance(
            source, (str, os.PathLike)) else source
        reader, source_path, is_buffer = DatasetSource(dataset), Path(dataset.root), False
    if isinstance(model, ModelSpec):  # named and loaded once every setting is checked
        model.check()
        model = model.load()
    native = not is_buffer and reader.lerobot
    source_root = source_path if source_path.is_dir() else source_path.parent
    for name, target in (("out", out), ("into", into)):
        if target is not None and not is_buffer and is_inside(Path(target), source_root):
            raise SettingError("{} " + literal(target) + " lies inside the dataset it relabels ("
                               + literal(source_root) + "); write it elsewhere: no command writes into a dataset "
                               "it reads", name)
    if out is not None and out.exists() and out.resolve() == source_path.resolve():
        raise SettingError("{} " + literal(out) + " is the replay buffer it relabels; pick another file", "out")
    if into is not None:
        into = Path(into)
        if not into.resolve().name or str(into) in ("", "."):
            raise SettingError("{} " + literal(repr(str(into))) + " names no new folder (an empty path reads as the "
                               "current folder); give a new folder for the rewarded dataset", "into")
        if not native:
            kind = "a replay buffer" if is_buffer else "a " + reader.dataset.format + " dataset"
            raise SettingError("{} writes a LeRobot dataset with the reward as a feature; " + literal(source_path)
                               + " is " + literal(kind) + ": use {} FILE.parquet", "into", "out")
        if into.exists() and (not into.is_dir() or any(into.iterdir())):
            shown = literal(into)
            if out is None and _remove_leftover_parts(into, source_path):
                shown += " (written by an earlier run, stopped before its clean-up: its parts folder is now removed)"
            raise SettingError("{} " + shown + " already exists; give a new folder for the rewarded dataset",
                               "into")
        if out is not None and is_inside(out, into):
            raise SettingError("{} " + literal(out) + " lies inside {} " + literal(into) + "; the new dataset "
                               "holds only the dataset's own files: write the parquet elsewhere", "out", "into")
        _check_rewardable(reader, into, link_videos)
    if len(reader.lengths) == 0:
        raise ValueError(f"{source_path}: no episodes to relabel")
    if goal_image is not None:
        keys, goal_text = [IMAGE_GOAL] * len(reader.lengths), None
    else:
        keys = ([text] * len(reader.lengths) if text is not None
                else [reader.text(e) for e in range(len(reader.lengths))])
        goal_text = text
    image_sha = None
    if goal_image is not None:
        goal_image = np.ascontiguousarray(np.asarray(goal_image, dtype=np.uint8))
        image_sha = hashlib.sha256(goal_image.tobytes() + str(goal_image.shape).encode()).hexdigest()[:24]

    target = out if out is not None else into.with_name(into.name + ".rewards.parquet")
    flag = "out" if out is not None else "into"
    parts_dir = target.with_name(target.name + ".parts")
    fingerprint = _fingerprint(model, source_path, reader, keys, text=text, image=image_sha, units=units,
                               camera=camera, frame_offset=frame_offset)
    manifest = parts_dir / _MANIFEST
    existed = parts_dir.exists()

    def check_parts(folder: Path) -> None:  # under the lock: one relabelling per output
        if existed and not manifest.is_file():
            raise SettingError(literal(parts_dir) + " holds no " + _MANIFEST + ", so its parts cannot be matched "
                               "to these settings; remove the folder to start over, or pick another {}", flag)
        check_settings(manifest, fingerprint, holds="an unfinished relabelling",
                       remedy=f"run it again with its settings, remove the folder to start over, or pick another "
                              f"--{flag}")

    hold.enter_context(claimed_folder(parts_dir, "relabel", "--" + flag, own_files=(_MANIFEST,), check=check_parts,
                                      shown=f"--{flag} {out if out is not None else into} (its parts folder "
                                            f"{parts_dir})"))

    scale = 1.0 / (1.0 - model.gamma) if units == "value" else 1.0
    with inference(model):
        if goal_image is not None:
            goals = {IMAGE_GOAL: model.encode_image(goal_image[None])[0]}
        else:
            distinct = sorted(set(keys))
            goals = dict(zip(distinct, model.encode_text(distinct)))
    if native:
        keys_schema = [("index", pa.int64()), ("episode_index", pa.int64()), ("frame_index", pa.int64())]
        reward_name = "next.reward"
    else:
        keys_schema = [("episode", pa.int64()), ("frame", pa.int64())] + ([("row", pa.int64())] if is_buffer else [])
        reward_name = "reward"
    metadata = {
        "reward_convention": REWARD_CONVENTION, "reward_column": reward_name, "units": units,
        "gamma": float(model.gamma), "scale": scale,
        "goal": {"kind": "image" if goal_image is not None else "text" if text is not None else "episode instruction",
                 "text": goal_text, "image": None if goal_image_path is None else str(goal_image_path),
                 "image_sha256": image_sha},
        "model": {"arch": model.config.arch, "weights_sha256": fingerprint["weights"], "precision": model.precision,
                  "autocast": fingerprint["autocast"], "backend": fingerprint["backend"],
                  "image_size": model.image_size},
        "source": {"path": str(source_path.resolve()),
                   "format": "replay-buffer" if is_buffer else reader.dataset.format,
                   "camera": None if is_buffer else getattr(reader.dataset, "camera", None),
                   "frame_offset": frame_offset},
    }
    schema = pa.schema(keys_schema + [(reward_name, pa.float32()), ("text", pa.dictionary(pa.int32(), pa.string()))],
                       metadata={METADATA_KEY: json.dumps(metadata).encode()})
    int_columns = [name for name, _ in keys_schema]
    parts = output_parts(chunk_episodes(reader.lengths))
    total = sum(int(n) for n in reader.lengths)
    todo = [k for k in range(len(parts)) if not (parts_dir / f"part-{k:05d}.parquet").is_file()]
    start_time = time.perf_counter()
    done = total - sum(_rows(c) for k in todo for c in parts[k])
    bar = tqdm(total=total, initial=done, desc="relabel", unit="frame", disable=not progress)
    for k in todo:
        columns: dict[str, list] = {name: [] for name in schema.names}
        for group in batch_groups(parts[k]):
            for chunk, values in zip(group, _values(model, reader, group, goals, keys, batch_size)):
                values = values * scale
                last = chunk.stop == chunk.length  # this chunk holds the episode's last frame
                rewards = np.diff(values).tolist() + ([None] if last else [])
                frame_ids = np.arange(chunk.start, chunk.start + len(rewards))
                episode_ids = np.full(len(rewards), reader.ids[chunk.episode])
                if native:
                    columns["index"].append(reader.index[chunk.episode][frame_ids])
                    columns["episode_index"].append(episode_ids)
                    columns["frame_index"].append(frame_ids)
                else:
                    columns["episode"].append(episode_ids)
                    columns["frame"].append(frame_ids)
                    if is_buffer:
                        columns["row"].append(reader.starts[chunk.episode] + frame_ids)
                columns[reward_name].extend(rewards)
                goal_of_row = "" if goal_image is not None else keys[chunk.episode]
                columns["text"].extend([goal_of_row] * len(rewards))
                bar.update(len(rewards))
        table = pa.table({name: (pa.array(np.concatenate(v), pa.int64()) if name in int_columns
                                 else pa.array(v, schema.field(name).type)) for name, v in columns.items()},
                         schema=schema)
        with output_file(parts_dir / f"part-{k:05d}.parquet") as tmp:
            pq.write_table(table, tmp)
    bar.close()
    rewards_table = pa.concat_tables([pq.read_table(parts_dir / f"part-{k:05d}.parquet", schema=schema)
                                      for k in range(len(parts))])
    if out is not None:
        with output_file(out) as tmp:
            pq.write_table(rewards_table, tmp)
    videos = None
    if into is not None:
        with naming_disk_full(into):
            videos = write_rewarded_dataset(reader.dataset, rewards_table, into, metadata, last_frame=last_frame,
                                            link_videos=link_videos)
    shutil.rmtree(parts_dir)
    return {"frames": total, "transitions": int(sum(max(int(n) - 1, 0) for n in reader.lengths)),
            "episodes": len(reader.lengths), "frames_this_run": total - done,
            "seconds": time.perf_counter() - start_time, "file": out, "dataset": into, "videos": videos}


def _remove_leftover_parts(into: Path, source_path: Path) -> bool:
    """Remove the parts folder a run left when it was stopped after writing `into` (the rewarded dataset of
    `source_path`) and before its clean-up; True when it did. A parts folder that is in use, or that
    belongs to other work, is kept."""
    from .data import open_dataset

    leftover = into.with_name(into.name + ".rewards.parquet.parts")
    if not (leftover / _MANIFEST).is_file():
        return False
    try:
        written = reward_metadata(data_files(open_dataset(into))[0])["source"]["path"]
        with lock_folder(leftover, "relabel", "--into"):
            if written != str(source_path.resolve()):
                return False
            shutil.rmtree(leftover)
    except (ValueError, OSError, IndexError, KeyError):  # not ours, unreadable, or in use: keep it
        return False
    return True


def _check_rewardable(reader: "DatasetSource", into: Path, link_videos: bool) -> None:
    """Before any encoding: a LeRobot dataset that can take a next.reward feature, every data row of
    which is a frame the relabelling scores (once), whose tree copies safely (`dataset_tree`), and
    whose videos can be hard-linked at `into` when that is asked."""
    import pyarrow.parquet as pq

    dataset = reader.dataset
    if "next.reward" in dataset.info.get("features", {}):
        raise SettingError(literal(dataset.root) + ": the dataset has a next.reward feature already; {} adds "
                           "one, so relabel a copy without it, or write the rewards beside it with {}", "into", "out")
    scored = np.concatenate(reader.index) if reader.index else np.zeros(0, np.int64)
    if len(np.unique(scored)) != len(scored):
        raise SettingError(literal(dataset.root) + ": the `index` column repeats values across episodes, so "
                           "rewards cannot be joined back row by row; {} needs one index per frame", "into")
    files, _ = dataset_tree(Path(dataset.root))
    for path in data_files(dataset):
        names = pq.read_schema(path).names
        if "index" not in names:
            raise SettingError(literal(path) + ": no `index` column (the global frame number LeRobot writes), so "
                               "rewards cannot be joined to its rows; {} needs it (has " + literal(", ".join(names))
                               + ")", "into")
        rows = pq.read_table(path, columns=["index"]).column("index").to_numpy()
        missing = rows[~np.isin(rows, scored)]
        if len(missing):
            raise SettingError(literal(path) + f": row index {int(missing[0])} belongs to no frame the dataset's "
                               "metadata lists (`liv data check " + literal(dataset.root) + "` shows what "
                               "disagrees); {} needs them to agree", "into")
    if link_videos:
        parent = into.resolve().parent
        while not parent.exists():
            parent = parent.parent
        if os.stat(parent).st_dev != os.stat(dataset.root).st_dev:
            raise SettingError(literal(into) + " lies on another file system than " + literal(dataset.root)
                               + ", so its videos cannot be hard-linked; leave out {} to copy them", "link_videos")


def data_files(dataset) -> list[Path]:
    """The data parquet files a LeRobot dataset's episodes name (each once, in order), links resolved."""
    return list(dict.fromkeys(Path(p).resolve() for p in dataset.data_paths))


def dataset_tree(root: Path) -> tuple[list[Path], list[tuple[Path, str]]]:
    """A dataset's files and links, as `write_rewarded_dataset` copies them: every regular file (paths
    relative to `root`, links not followed; hidden trees such as .git left out) and every link with
    where it points, made relative. A link that leads out of the root, or nowhere, is refused, so no
    file from outside a dataset ends up in its copy (an archiver's rule)."""
    root = root.resolve()
    files, links = [], []
    for folder, dirs, names in os.walk(root):  # os.walk does not follow links to folders
        here = Path(folder)
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(names) + [d for d in dirs if (here / d).is_symlink()]:
            path = here / name
            if name.startswith("."):
                continue
            rel = path.relative_to(root)
            if path.is_symlink():
                try:
                    target = path.resolve()
                except (RuntimeError, OSError):  # Python 3.11 raises RuntimeError on a loop, later ones OSError
                    raise SettingError(literal(path) + " is a link that loops back on itself (" + literal(
                        os.readlink(path)) + " ...); remove it before {}", "into") from None
                if not target.exists():
                    raise SettingError(literal(path) + " is a link to " + literal(os.readlink(path)) + ", which does "
                                       "not exist; fix or remove the link before {}", "into")
                if target != root and root not in target.parents:
                    raise SettingError(literal(path) + " is a link to " + literal(target) + ", outside the dataset "
                                       + literal(root) + "; {} copies only the dataset's own files: copy that file "
                                       "into the dataset, or remove the link", "into")
                links.append((rel, os.path.relpath(target, path.parent)))
            elif path.is_file():
                files.append(rel)
    dirs_linked = {rel for rel, _ in links}
    files = [f for f in files if not any(parent in dirs_linked for parent in f.parents)]
    return files, links


VIDEO_SUFFIXES = (".mp4", ".mkv", ".webm", ".mov", ".avi")
FICLONE = 0x40049409  # Linux's ioctl that shares a file's blocks copy-on-write (btrfs, XFS with reflink, bcachefs)


def copy_file(src: Path, dst: Path) -> str:
    """`src` copied to `dst` (metadata too): a copy-on-write reflink where the file system has one, else
    a byte copy; either way independent of `src`. Returns "reflink" or "copy"."""
    import fcntl

    with open(src, "rb") as source, open(dst, "wb") as target:
        try:
            fcntl.ioctl(target.fileno(), FICLONE, source.fileno())
            how = "reflink"
        except OSError:
            how = "copy"
    if how == "copy":
        shutil.copyfile(src, dst)
    shutil.copystat(src, dst)
    return how


def write_rewarded_dataset(dataset, rewards, into: str | os.PathLike, metadata: dict, *, last_frame: str = "zero",
                           link_videos: bool = False) -> dict:
    """A copy of LeRobot dataset `dataset` at `into`, of its own version, with the per-frame features
    `next.reward` (float32) and, where the source has none, `next.done` (True on each episode's last
    frame). An episode's last frame starts no transition: its reward is 0 with `last_frame="zero"` (the
    default; every row finite, as LeRobot's checker wants) or NaN with "nan". Every data file the
    episodes name is rewritten wherever it lies in the root; every other file is copied (a reflink
    where the file system has one); links inside the root stay links. The copy is independent of the
    source; `link_videos` hard-links the videos instead (editing one in place then edits the source's:
    said at run time). Stats files gain the new features' statistics (LeRobot's keys, quantiles
    included). Written under a temporary name and renamed when complete. Returns how the videos were
    placed: {"reflink": n, "copy": n, "hard link": n}."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .data.stats import aggregate, to_json, vector_stats

    root, into = Path(dataset.root).resolve(), Path(into)
    fill = 0.0 if last_frame == "zero" else np.nan
    index = rewards.column("index").to_numpy()
    values = rewards.column("next.reward").to_numpy(zero_copy_only=False).astype(np.float32)  # null -> NaN
    lengths = np.array([ep.length for ep in dataset.episodes])
    episode_of = rewards.column("episode_index").to_numpy()
    last = rewards.column("frame_index").to_numpy() == lengths[episode_of] - 1  # it starts no transition
    values = np.where(last, np.float32(fill), values)
    by_index = dict(zip(index.tolist(), values.tolist()))
    if len(by_index) != len(index):
        raise ValueError(f"{root}: the `index` column repeats values; rewards cannot be joined back row by row")
    done_of = dict(zip(index.tolist(), last.tolist()))
    add_done = "next.done" not in dataset.info.get("features", {})
    order = np.argsort(episode_of, kind="stable")  # each episode's rows, found once, not by a scan per episode
    bounds = np.r_[0, np.flatnonzero(np.diff(episode_of[order])) + 1, len(order)]
    episodes = {int(episode_of[order[a]]): order[a:b] for a, b in zip(bounds[:-1], bounds[1:])}
    new = {"next.reward": values} | ({"next.done": last.astype(np.float64)} if add_done else {})
    per_episode = {name: {e: vector_stats(column[rows]) for e, rows in episodes.items()}
                   for name, column in new.items()}
    empty = vector_stats(np.zeros((0, 1)))
    metadata = {**metadata, "last_frame": last_frame, "last_frame_means": LAST_FRAME[last_frame],
                "done_column": "next.done" if add_done else None}
    files, links = dataset_tree(root)
    rewritten = {p.relative_to(root) for p in data_files(dataset)}
    videos = {rel for rel in files if rel.suffix.lower() in VIDEO_SUFFIXES}  # every camera's, not only the one read
    placed = {"reflink": 0, "copy": 0, "hard link": 0}
    with atomic_folder(into) as tmp:
        for rel in files:
            src, dst = root / rel, tmp / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            if rel in rewritten:
                table = pq.read_table(src)
                if "next.reward" in table.column_names:
                    raise ValueError(f"{src}: the dataset already has a next.reward column; relabel a dataset "
                                     f"without one")
                rows = table.column("index").to_numpy()
                missing = [int(i) for i in rows if int(i) not in by_index]
                if missing:
                    raise ValueError(f"{src}: row index {missing[0]} has no reward (the dataset changed while "
                                     f"it was relabelled?)")
                table = table.append_column("next.reward", pa.array(np.array([by_index[int(i)] for i in rows],
                                                                             np.float32), pa.float32()))
                if add_done:
                    table = table.append_column("next.done", pa.array([bool(done_of[int(i)]) for i in rows],
                                                                      pa.bool_()))
                meta = dict(table.schema.metadata or {})
                meta[METADATA_KEY] = json.dumps(metadata).encode()
                pq.write_table(table.replace_schema_metadata(meta), dst)
            elif rel in videos and link_videos:
                os.link(src, dst)
                placed["hard link"] += 1
            else:
                how = copy_file(src, dst)
                if rel in videos:
                    placed[how] += 1
        for rel, target in links:
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            os.symlink(target, tmp / rel)
        info_path = tmp / "meta" / "info.json"
        info = json.loads(info_path.read_text())
        info["features"]["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
        if add_done:
            info["features"]["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
        info_path.write_text(json.dumps(info, indent=4) + "\n")
        totals = {name: to_json(aggregate(list(per.values()))) for name, per in per_episode.items()}
        stats_path = tmp / "meta" / "stats.json"
        stats = json.loads(stats_path.read_text()) if stats_path.is_file() else {}
        stats_path.write_text(json.dumps({**stats, **totals}, indent=4) + "\n")
        episode_stats = tmp / "meta" / "episodes_stats.jsonl"  # v2.1
        if episode_stats.is_file():
            lines = []
            for line in episode_stats.read_text().splitlines():
                if line.strip():
                    row = json.loads(line)
                    e = int(row["episode_index"])
                    row.setdefault("stats", {}).update({name: to_json(per.get(e, empty))
                                                        for name, per in per_episode.items()})
                    lines.append(json.dumps(row))
            episode_stats.write_text("\n".join(lines) + "\n")
        for path in sorted((tmp / "meta" / "episodes").glob("*/*.parquet")):  # v3.0: per-episode stats columns
            table = pq.read_table(path)
            if not any(name.startswith("stats/") for name in table.column_names):
                continue
            rows = [int(e) for e in table.column("episode_index").to_pylist()]
            for name, per in per_episode.items():
                for key in empty:
                    kind = pa.int64() if key == "count" else pa.float64()
                    table = table.append_column(f"stats/{name}/{key}", pa.array(
                        [np.asarray(per.get(e, empty)[key]).ravel().tolist() for e in rows], pa.list_(kind)))
            pq.write_table(table, path)
    if link_videos:
        log.warning("%s: its %d videos are hard links to %s's: editing one in place (ffmpeg -y, an editor) edits the "
                    "source's too", into, placed["hard link"], root)
    return placed


@optional_flags
@dataclass
class RelabelArgs:
    """Per-transition rewards S(t+1, goal) - S(t, goal) of every frame of a dataset or a replay-buffer
    .npz (obs, episode, task), streamed in chunks. --out writes them as parquet: for a LeRobot dataset
    under its own keys (index, episode_index, frame_index) and LeRobot's `next.reward`, else episode,
    frame, [row,] reward; the reward is null on each episode's last frame, and the settings (convention,
    units, gamma, goal, model) are in the schema metadata. --into writes a LeRobot dataset as a new
    dataset with next.reward as a feature, videos linked. A killed run continues where it stopped."""

    data: Path
    """A dataset (any format `liv data check` reads) or a replay-buffer .npz."""
    out: Optional[Path] = None
    """The .parquet file to write (unfinished work waits in OUT.parts/)."""
    into: Optional[Path] = None
    """LeRobot datasets: a new dataset folder, a copy of --data (same version) with the reward as the
    feature next.reward and the feature next.done (True on each episode's last frame) where the source
    has none. The copy is independent of the source: videos are copied (a copy-on-write reflink where
    the file system has one, e.g. btrfs or XFS), links inside the dataset stay links, links out of it are
    refused."""
    last_frame: Literal["zero", "nan"] = "zero"
    """With --into: next.reward on each episode's last frame, which starts no transition: zero (every row
    finite, as LeRobot's checker wants) or nan (open-liv's output before)."""
    link_videos: bool = False
    """With --into: hard-link the videos instead of copying them (no extra space, same file system only).
    Editing a video of the new dataset in place (ffmpeg -y, an editor) then edits the source's too."""
    weights: Model = field(default_factory=ModelSpec)
    text_from_task: bool = False
    """The goal of each episode is its own instruction (the dataset's text, the buffer's task)."""
    text: Optional[str] = None
    """One text goal for every episode instead."""
    goal_image: Optional[Path] = None
    """One image goal (a PNG/JPEG) for every episode instead."""
    units: Literal["similarity", "value"] = "similarity"
    """similarity: S(t+1) - S(t); value: the same divided by 1 - gamma (the paper's eq. 2)."""
    read: Read = field(default_factory=ReadOptions)
    batch_size: int = 64
    """Frames per forward pass."""


def relabel(args: RelabelArgs) -> dict:
    """`liv relabel`: the flags checked, the model named and the outputs' folders checked before the model
    loads, then `relabel_dataset`; returns its result."""
    from .data.base import read_image

    if args.data.suffix == ".npz" and args.read.given():
        raise SettingError("{} and {} apply to datasets, not to a replay-buffer .npz", "camera", "frame_offset")
    for target, flag in ((args.out, "--out"), (args.into, "--into")):
        if target is not None:
            writable_dir(target.parent, flag)
    goal = None if args.goal_image is None else read_image(args.goal_image)
    return relabel_dataset(args.weights, args.data, args.out, into=args.into, text=args.text,
                           text_from_task=args.text_from_task, goal_image=goal, goal_image_path=args.goal_image,
                           units=args.units, batch_size=args.batch_size, camera=args.read.camera,
                           frame_offset=args.read.frame_offset, last_frame=args.last_frame,
                           link_videos=args.link_videos)
