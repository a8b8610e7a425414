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
import glob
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
import tyro

from .flags import Model, Read, optional_flags
from .jobs import (
    SettingError,
    atomic_folder,
    atomic_write_json,
    atomic_write_text,
    check_replaceable,
    check_settings,
    check_text_goal,
    claimed_folder,
    dataset_root,
    is_inside,
    literal,
    lock_folder,
    naming_disk_full,
    output_file,
    read_settings,
    refuse_inputs,
    writable_dir,
)
from .model import check_text_length
from .modelspec import ModelSpec
from .readoptions import ReadOptions
from .reward import DEFAULT_BATCH, encode_frames, inference
from .runs import input_paths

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

    from .data.base import regular_file

    meta = pq.read_schema(regular_file(path)).metadata or {}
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
        from .data.base import regular_file

        self.path = Path(path)
        try:
            with zipfile.ZipFile(regular_file(self.path)) as archive:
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
        ids = _integer_ids(self.path, ids)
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


def _integer_ids(path: Path, ids: np.ndarray) -> np.ndarray:
    """A buffer's `episode` array as int64: integers, or floats that are whole numbers; anything else (a
    NaN, a fraction, strings) is a ValueError naming the file, the array and the first row that is not."""
    if np.issubdtype(ids.dtype, np.integer):
        return ids
    if np.issubdtype(ids.dtype, np.floating):
        bad = np.flatnonzero(~np.isfinite(ids) | (ids != np.round(ids)))
        if not len(bad):
            return ids.astype(np.int64)
        raise ValueError(f"{path}: array episode holds {ids[bad[0]]} at row {bad[0]} ({len(bad)} such rows); episode "
                         f"ids must be whole numbers: save them as integers (np.int64)")
    raise ValueError(f"{path}: array episode is of type {ids.dtype}; episode ids must be integers (np.int64)")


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
    for episode in range(len(lengths)):
        length = int(lengths[episode])
        if length == 0:  # no frame, no transition: nothing to write
            continue
        for start in range(0, max(length - 1, 1), chunk_frames):
            chunks.append(Chunk(int(episode), start, min(start + chunk_frames + 1, length), length))
    return chunks


def _rows(chunk: Chunk) -> int:
    """Output rows of a chunk: one per transition, plus the null of the episode's last frame."""
    return chunk.stop - chunk.start - (0 if chunk.stop == chunk.length else 1)


def output_parts(chunks: list[Chunk], part_frames: int | None = None) -> list[list[Chunk]]:
    """The chunks cut into output parts of whole episodes, each about `part_frames` (PART_FRAMES) rows or
    one longer episode: one parquet file each while running, the unit of resumption and of Ray's tasks."""
    part_frames = part_frames or PART_FRAMES
    parts, current, count = [], [], 0
    for chunk in chunks:
        current.append(chunk)
        count += _rows(chunk)
        if count >= part_frames and chunk.stop == chunk.length:
            parts.append(current)
            current, count = [], 0
    if current:
        parts.append(current)
    return parts


def parse_shard(text: str) -> tuple[int, int]:
    """"I/N" as (I, N), 0 <= I < N; anything else is a SettingError naming the form."""
    index, _, count = str(text).partition("/")
    try:
        i, n = int(index), int(count)
    except ValueError:
        raise SettingError("{} " + literal(repr(str(text))) + ": give I/N, the I-th of N shards counted from 0 "
                           "(e.g. 0/4 ... 3/4)", "shard") from None
    if n < 1 or not 0 <= i < n:
        raise SettingError("{} " + literal(text) + ": " + (f"N must be >= 1; got {n}" if n < 1 else
                           f"the shard index runs from 0 to {n - 1}; got {i}"), "shard")
    return i, n


def shard_runs(sizes, index: int, count: int) -> list[int]:
    """The positions of shard `index` of `count` over items of `sizes` (the parts' rows): a run of
    consecutive items, the runs about equal in size (an item goes to the shard its middle falls in).
    It depends only on the sizes, so every machine computes the same split; a shard may hold none."""
    sizes = np.asarray([int(n) for n in sizes], np.int64)
    total = int(sizes.sum())
    if total == 0:
        return [k for k in range(len(sizes)) if k * count // max(len(sizes), 1) == index]
    middles = 2 * np.cumsum(sizes) - sizes  # twice each middle's offset: integers, no rounding
    owner = np.minimum(middles * count // (2 * total), count - 1)
    return np.flatnonzero(owner == index).tolist()


def shard_episodes(lengths, index: int, count: int, part_frames: int | None = None) -> list[int]:
    """The episode positions of shard `index` of `count` of a relabelling of episodes of `lengths`: the
    episodes of a run of its parts (`output_parts`, cut from the whole dataset, so the same whatever the
    shard count), the runs about equal in frames."""
    parts = output_parts(chunk_episodes(lengths), part_frames)
    picked = shard_runs([sum(_rows(c) for c in part) for part in parts], index, count)
    return list(dict.fromkeys(c.episode for k in picked for c in parts[k]))


def shard_folder(target: Path, index: int, count: int) -> Path:
    """Where shard `index` of `count` of the relabelling that writes `target` keeps its parts."""
    return target.with_name(f"{target.name}.shard-{index}-of-{count}.parts")


def score_part(model, reader, part: list[Chunk], goals: dict, keys: list[str], schema, *, scale: float,
               batch_size: int, on_rows=None):
    """The rows of one output part as a pyarrow table of `schema`: S(t+1, goal) - S(t, goal), times `scale`,
    for every frame of its chunks. Its chunks are encoded in groups (`batch_groups`) fixed by the part
    alone, so a part's rows are the same bytes whichever process, shard or Ray actor scores it.
    `on_rows(n)` hears each chunk's row count."""
    import pyarrow as pa

    names = schema.names
    reward_name = names[-2]
    columns: dict[str, list] = {name: [] for name in names}
    scored = ((chunk, values) for group in batch_groups(part)
              for chunk, values in zip(group, _values(model, reader, group, goals, keys, batch_size)))
    for chunk, values in scored:
        values = values * scale
        last = chunk.stop == chunk.length  # this chunk holds the episode's last frame
        rewards = np.diff(values).tolist() + ([None] if last else [])
        frame_ids = np.arange(chunk.start, chunk.start + len(rewards))
        episode_ids = np.full(len(rewards), reader.ids[chunk.episode])
        if "index" in names:  # a LeRobot dataset's own keys
            columns["index"].append(reader.index[chunk.episode][frame_ids])
            columns["episode_index"].append(episode_ids)
            columns["frame_index"].append(frame_ids)
        else:
            columns["episode"].append(episode_ids)
            columns["frame"].append(frame_ids)
            if "row" in names:
                columns["row"].append(reader.starts[chunk.episode] + frame_ids)
        columns[reward_name].extend(rewards)
        columns["text"].extend([keys[chunk.episode] if keys[chunk.episode] != IMAGE_GOAL else ""] * len(rewards))
        if on_rows is not None:
            on_rows(len(rewards))
    ints = names[:-2]
    return pa.table({name: (pa.array(np.concatenate(v) if v else np.zeros(0, np.int64), pa.int64()) if name in ints
                            else pa.array(v, schema.field(name).type)) for name, v in columns.items()},
                    schema=schema)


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


def goal_embeddings(model, keys: list[str], goal_image: np.ndarray | None) -> dict:
    """The goal embedding of each distinct key: the image goal, or each text."""
    with inference(model):
        if goal_image is not None:
            return {IMAGE_GOAL: model.encode_image(goal_image[None])[0]}
        distinct = sorted(set(keys))
        return dict(zip(distinct, model.encode_text(distinct)))


def _refuse_into_source(target, name: str, source_root: Path) -> None:
    """No relabelling writes its --out or --into inside the dataset it relabels (`source_root`)."""
    if is_inside(Path(target), source_root):
        raise SettingError("{} " + literal(target) + " lies inside the dataset it relabels (" + literal(source_root)
                           + "); write it elsewhere: no command writes into a dataset it reads", name)


def open_source(source, camera: str | None = None, frame_offset: int = 0):
    """(reader, its path, is a replay buffer) for a dataset path or object, or a replay-buffer .npz."""
    if isinstance(source, (str, os.PathLike)) and Path(source).suffix == ".npz":
        return ReplayBuffer(source), Path(source), True
    from .data import open_dataset

    dataset = open_dataset(source, camera=camera, frame_offset=frame_offset) if isinstance(
        source, (str, os.PathLike)) else source
    return DatasetSource(dataset), Path(dataset.root), False


def _actor_model(spec: dict, gpus: float, cpus: float):
    """The model a Ray actor (or its probe) scores with: `spec` loaded with its share of threads, on its GPU."""
    import socket

    import torch

    torch.set_num_threads(max(1, int(cpus)))
    model = ModelSpec.from_dict(spec).load()
    if gpus > 0:
        if not torch.cuda.is_available():
            raise RuntimeError(f"a Ray actor on {socket.gethostname()} was given a GPU share, but torch sees no CUDA "
                               f"device there")
        model = model.to("cuda")
    return model


def _model_identity(model, threads: int | None = None) -> dict:
    """What a model is: its `model_fingerprint` with the torch threads it scores with (`threads`, default
    this process's: a reduction's last bits follow them), and what the output's metadata needs."""
    import torch

    from .model import numerics_path
    from .modelspec import model_fingerprint

    identity = {**model_fingerprint(model), "threads": threads or torch.get_num_threads(),
                "numerics": numerics_path(model.device, model.autocast_dtype())}  # the CPU's ISA, or the GPU
    return {"identity": identity, "gamma": float(model.gamma), "arch": model.config.arch,
            "image_size": model.image_size, "context_length": model.config.context_length}


def _actor_identity(spec: dict, gpus: float, cpus: float) -> dict:
    """`_model_identity` of the model as an actor of that share runs it."""
    return _model_identity(_actor_model(spec, gpus, cpus))


class _ActorWork:
    """One Ray actor's scoring: its own model (checked to run the parts' numeric path) and reader of the
    dataset; called with a part's row, it returns `score_part`'s table."""

    def __init__(self, spec: dict, source: str, camera, frame_offset: int, lengths: list[int], keys: list[str],
                 goal_image, schema, scale: float, batch_size: int, identity: dict, gpus: float, cpus: float):
        import socket

        self.model = _actor_model(spec, gpus, cpus)
        got = _model_identity(self.model)["identity"]
        differ = [k for k in ("weights", *NUMERIC_PATH) if str(got[k]) != str(identity[k])]
        if differ:  # parts of one file come from one numeric path
            raise RuntimeError(f"the Ray actor on {socket.gethostname()} runs the model with "
                               + ", ".join(f"{k} {got[k]}" for k in differ) + " where the parts record "
                               + ", ".join(f"{k} {identity[k]}" for k in differ)
                               + ": give every node the same --precision and --backend (and --actor-cpus), or "
                               "relabel on like nodes")
        self.reader = open_source(source, camera, frame_offset)[0]
        if [int(n) for n in self.reader.lengths] != lengths:
            raise RuntimeError(f"{source} as read on {socket.gethostname()} has other episodes than on the driver "
                               f"(the dataset differs between the nodes, or changed)")
        self.keys, self.schema, self.scale, self.batch_size = keys, schema, scale, batch_size
        self.goals = goal_embeddings(self.model, keys, goal_image)

    def __call__(self, row: dict):
        part = [Chunk(*c) for c in zip(row["episode"], row["start"], row["stop"], row["length"])]
        return score_part(self.model, self.reader, part, self.goals, self.keys, self.schema, scale=self.scale,
                          batch_size=self.batch_size)


# where the numbers came from (a merge's shards agree on it): each changes a reward's last bits
NUMERIC_PATH = ("precision", "autocast", "backend", "threads", "device", "numerics")


def _fingerprint(identity: dict, source_path: Path, reader, texts: list[str], part_frames: int, **settings) -> dict:
    """What the parts depend on: a resumed run (and every shard of a merge) must match it exactly.
    `identity`: the model's `model_fingerprint`."""
    from .policy.embeddings import dataset_signature

    stat = source_path.stat() if source_path.is_file() else None
    episodes = hashlib.sha256(json.dumps([[int(n) for n in reader.lengths], texts]).encode()).hexdigest()[:24]
    # a dataset's content, not only its shape: every file's size and time (one of the same shape swapped in differs)
    files = None if isinstance(reader, ReplayBuffer) else dataset_signature(reader.dataset)["files"]
    return {"source": str(source_path.resolve()), "source_size": stat.st_size if stat else None,
            "source_mtime": stat.st_mtime if stat else None, "source_files": files, "episodes": episodes,
            # parts of one file come from one numeric path: backends and precisions differ in the 3rd decimal,
            # thread counts in the last bits
            "weights": identity["weights"], "precision": identity["precision"], "autocast": str(identity["autocast"]),
            "backend": identity["backend"], "threads": identity["threads"], "device": identity["device"],
            "numerics": identity["numerics"],
            # parts of whole episodes, cut from the whole dataset (those of the older rule, which could cut an
            # episode, are refused as other settings)
            "chunk_frames": CHUNK_FRAMES, "part_frames": part_frames, "parts": "whole episodes", **settings}


@dataclass
class RayOptions:
    """With --engine ray (`relabel_dataset(engine="ray")`): the Ray cluster, and each actor's share of it."""

    ray_address: Optional[str] = None
    """A running Ray cluster to join (ray://HOST:10001, or auto); none: start Ray here with this machine's
    cores."""
    actors: Optional[int] = None
    """Actors, each with its own model (default: the CPUs, or with --actor-gpus the GPUs, Ray offers,
    divided by each actor's share)."""
    actor_cpus: float = 1.0
    """CPUs per actor (its torch threads)."""
    actor_gpus: float = 0.0
    """GPUs per actor (0: the actors run on CPUs; > 0: each scores on its GPU)."""


def relabel_dataset(model, source: str | os.PathLike | Any, out: str | os.PathLike | None = None, *,
                    into: str | os.PathLike | None = None, text: str | None = None, text_from_task: bool = False,
                    goal_image: Any = None, goal_image_path: str | os.PathLike | None = None,
                    units: str = "similarity", batch_size: int = DEFAULT_BATCH, progress: bool = True,
                    camera: str | None = None, frame_offset: int = 0, last_frame: str = "zero",
                    link_videos: bool = False, shard: tuple[int, int] | str | None = None, merge: bool = False,
                    engine: str = "local", ray: RayOptions | None = None, part_frames: int | None = None,
                    overwrite: bool = False) -> dict:
    """Per-transition rewards of every episode of `source` (a dataset path or object, or a replay-buffer
    .npz), scored by `model` (a loaded model, or a `ModelSpec`, loaded once the settings are checked),
    toward its own instruction (`text_from_task`), one `text` or one `goal_image` (uint8 H,W,3),
    written to the parquet file `out` and/or, for a LeRobot source, as a new dataset `into`
    (`write_rewarded_dataset`: `last_frame` and `link_videos` as there).

    `shard=(I, N)` (or "I/N") scores only the I-th of N runs of whole parts (`shard_episodes`) into its
    own parts folder and writes no output; `merge=True` then checks that all N shards are there, finished
    and of these settings, and writes `out`/`into` as one run would, byte for byte. `engine="ray"` scores
    the parts on Ray actors (`RayOptions`; `model` must be a `ModelSpec`, a dataset a path): the same parts,
    so resume and merge work across engines. `part_frames`: rows per part (default PART_FRAMES).
    An `out` file is replaced only when open-liv wrote it (`jobs.check_replaceable`), or with `overwrite`.

    Resumes a killed run of the same settings; refuses to mix parts of other settings, and a second
    run on the same output while one is running (the parts folder is locked).
    Returns {"frames", "transitions", "episodes", "frames_this_run", "seconds", "file", "dataset",
    "videos", "shard", "parts"}.
    """
    with contextlib.ExitStack() as hold:
        return _relabel(model, source, out, into, hold, text=text, text_from_task=text_from_task,
                        goal_image=goal_image, goal_image_path=goal_image_path, units=units, batch_size=batch_size,
                        progress=progress, camera=camera, frame_offset=frame_offset, last_frame=last_frame,
                        link_videos=link_videos, shard=shard, merge=merge, engine=engine, ray_options=ray,
                        part_frames=part_frames, overwrite=overwrite)


def _relabel(model, source, out, into, hold: contextlib.ExitStack, *, text, text_from_task, goal_image,
             goal_image_path, units, batch_size, progress, camera, frame_offset, last_frame, link_videos, shard,
             merge, engine, ray_options, part_frames, overwrite) -> dict:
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
    part_frames = PART_FRAMES if part_frames is None else part_frames
    if part_frames < 1:
        raise SettingError("{} must be >= 1; got " + literal(part_frames), "part_frames")
    if shard is not None:
        shard = parse_shard(shard) if isinstance(shard, str) else parse_shard(f"{shard[0]}/{shard[1]}")
        if merge:
            raise SettingError("{} joins the finished shards, {} scores one: give one of them", "merge", "shard")
    if engine not in ("local", "ray"):
        raise SettingError("{} must be local or ray; got " + literal(repr(engine)), "engine")
    if engine == "local" and ray_options is not None and ray_options != RayOptions():
        raise SettingError("Ray's settings ({}, {}, {}, {}) apply to {} ray", "ray_address", "actors", "actor_cpus",
                           "actor_gpus", "engine")
    if engine == "ray" and merge:
        raise SettingError("{} only joins finished parts and scores nothing: leave out {}", "merge", "engine")
    if out is None and into is None:
        raise SettingError("give where to write: {} FILE.parquet, {} NEW_DATASET, or both", "out", "into")
    if out is not None:
        out = Path(out)
        if out.suffix != ".parquet":
            raise SettingError("{} " + literal(out) + ": give a .parquet file to write", "out")
        if out.is_dir():
            raise SettingError("{} " + literal(out) + " is a folder; give the .parquet file to write", "out")
    ray_engine = None
    if engine == "ray":  # checked before anything is read
        from .relabel_ray import RayEngine

        if not isinstance(model, ModelSpec):
            raise SettingError("{} ray loads a model in every actor, so name it ({} DIR or ARCH), not a loaded "
                               "model", "engine", "model")
        model.check()
        if not isinstance(source, (str, os.PathLike)):
            raise SettingError("{} ray opens the dataset in every actor: give its path, not a dataset object",
                               "engine")
        ray_options = ray_options or RayOptions()
        ray_engine = RayEngine(ray_options)
        hold.callback(ray_engine.close)
        spec = model.resolved().to_dict()  # a model folder by its absolute path: actors start elsewhere
    reader, source_path, is_buffer = open_source(source, camera, frame_offset)
    source_root = source_path if source_path.is_dir() else source_path.parent
    model_and_goal = input_paths([model if isinstance(model, ModelSpec) else None, goal_image_path])
    for name, target in (("out", out), ("into", into)):  # what it reads first: --overwrite never writes into it
        if target is not None and not is_buffer:
            _refuse_into_source(target, name, source_root)
        if target is not None:
            refuse_inputs(target, model_and_goal, "relabel", "--" + name)
    if out is not None and out.exists() and out.resolve() == source_path.resolve():
        raise SettingError("{} " + literal(out) + " is the replay buffer it relabels; pick another file", "out")
    if out is not None:
        check_replaceable(out, "--out", overwrite=overwrite)  # a user's file is never replaced unasked
    if ray_engine is not None:  # the actors' numeric path: here's, on CPUs here; else asked of a probe actor
        if ray_options.ray_address is None and ray_options.actor_gpus == 0:
            probed = _model_identity(model.load(), threads=max(1, int(ray_options.actor_cpus)))
        else:
            probed = ray_engine.probe(_actor_identity, spec, ray_options.actor_gpus, ray_options.actor_cpus)
        identity, info = probed["identity"], probed
    else:
        if isinstance(model, ModelSpec):  # named and loaded once every setting is checked
            model.check()
            model = model.load()
        info = _model_identity(model)
        identity = info["identity"]
    native = not is_buffer and reader.lerobot
    if into is not None:
        into = Path(into)
        if not into.resolve().name or str(into) in ("", "."):
            raise SettingError("{} " + literal(repr(str(into))) + " names no new folder (an empty path reads as the "
                               "current folder); give a new folder for the rewarded dataset", "into")
        if not native:
            kind = "a replay buffer" if is_buffer else "a " + reader.dataset.format + " dataset"
            raise SettingError("{} writes a LeRobot dataset with the reward as a feature; " + literal(source_path)
                               + " is " + literal(kind) + ": use {} FILE.parquet", "into", "out")
        if os.path.lexists(into) and (into.is_symlink() or not into.is_dir() or any(into.iterdir())):
            shown = literal(into)
            if out is None and _remove_leftover_parts(into):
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
        # said here, before the progress bar and any actor (whose log the driver does not show)
        for goal in sorted(set(keys)):
            if ray_engine is None:
                model.check_text(goal)
            else:
                check_text_length(goal, info["context_length"], strict=model.strict_text)
    image_sha = None
    if goal_image is not None:
        goal_image = np.ascontiguousarray(np.asarray(goal_image, dtype=np.uint8))
        image_sha = hashlib.sha256(goal_image.tobytes() + str(goal_image.shape).encode()).hexdigest()[:24]

    target = out if out is not None else into.with_name(into.name + ".rewards.parquet")
    flag = "out" if out is not None else "into"
    fingerprint = _fingerprint(identity, source_path, reader, keys, part_frames, text=text, image=image_sha,
                               units=units, camera=camera, frame_offset=frame_offset, batch_size=batch_size)
    start_time = time.perf_counter()
    if merge:  # the shards' parts, checked; their numeric path is the output's
        parts = output_parts(chunk_episodes(reader.lengths), part_frames)
        shard_parts, fingerprint, parts_dirs = _finished_shards(target, fingerprint, flag, hold, len(parts))
        part_files, total_run, done = shard_parts, 0, 0
    else:
        parts_dir = target.with_name(target.name + ".parts") if shard is None else shard_folder(target, *shard)
        parts_dirs = [parts_dir]
        settings = fingerprint if shard is None else {**fingerprint, "shard": f"{shard[0]}/{shard[1]}"}
        manifest = parts_dir / _MANIFEST
        existed = parts_dir.exists()

        def check_parts(folder: Path) -> None:  # under the lock: one relabelling per output
            if existed and not manifest.is_file():
                raise SettingError(literal(parts_dir) + " holds no " + _MANIFEST + ", so its parts cannot be "
                                   "matched to these settings; remove the folder to start over, or pick another {}",
                                   flag)
            check_settings(manifest, settings, holds="an unfinished relabelling" if shard is None else
                           f"shard {shard[0]}/{shard[1]} of a relabelling",
                           remedy=f"run it again with its settings, remove the folder to start over, or pick another "
                                  f"--{flag}")

        hold.enter_context(claimed_folder(parts_dir, "relabel", "--" + flag, own_files=(_MANIFEST,),
                                          check=check_parts, shown=f"--{flag} {target if out is not None else into} "
                                                                   f"(its parts folder {parts_dir})",
                                          derived=f"the parts folder of --{flag} {out if out is not None else into}"))
        (parts_dir / _COMPLETE).unlink(missing_ok=True)
        parts = output_parts(chunk_episodes(reader.lengths), part_frames)  # the whole dataset's, numbered
        picked = (list(range(len(parts))) if shard is None
                  else shard_runs([sum(_rows(c) for c in part) for part in parts], *shard))
        selected = list(dict.fromkeys(c.episode for k in picked for c in parts[k]))
        part_files = {k: parts_dir / f"part-{k:05d}.parquet" for k in picked}
        total_run = sum(int(reader.lengths[e]) for e in selected)
        todo = [k for k in picked if not part_files[k].is_file()]
        done = total_run - sum(_rows(c) for k in todo for c in parts[k])
    scale = 1.0 / (1.0 - info["gamma"]) if units == "value" else 1.0
    if native:
        keys_schema = [("index", pa.int64()), ("episode_index", pa.int64()), ("frame_index", pa.int64())]
        reward_name = "next.reward"
    else:
        keys_schema = [("episode", pa.int64()), ("frame", pa.int64())] + ([("row", pa.int64())] if is_buffer else [])
        reward_name = "reward"
    metadata = {
        "reward_convention": REWARD_CONVENTION, "reward_column": reward_name, "units": units,
        "gamma": info["gamma"], "scale": scale,
        "goal": {"kind": "image" if goal_image is not None else "text" if text is not None else "episode instruction",
                 "text": goal_text, "image": None if goal_image_path is None else str(goal_image_path),
                 "image_sha256": image_sha},
        "model": {"arch": info["arch"], "weights_sha256": fingerprint["weights"], "precision": fingerprint["precision"],
                  "autocast": fingerprint["autocast"], "backend": fingerprint["backend"],
                  "threads": fingerprint["threads"], "device": fingerprint["device"],
                  "numerics": fingerprint["numerics"],
                  "image_size": info["image_size"]},
        "source": {"path": str(source_path.resolve()),
                   "format": "replay-buffer" if is_buffer else reader.dataset.format,
                   "camera": None if is_buffer else getattr(reader.dataset, "camera", None),
                   "frame_offset": frame_offset},
    }
    schema = pa.schema(keys_schema + [(reward_name, pa.float32()), ("text", pa.dictionary(pa.int32(), pa.string()))],
                       metadata={METADATA_KEY: json.dumps(metadata).encode()})
    if not merge:
        bar = tqdm(total=total_run, initial=done, desc="relabel" if shard is None else f"relabel {shard[0]}/{shard[1]}",
                   unit="frame", disable=not progress)
        if ray_engine is not None:
            work = dict(spec=spec, source=str(Path(source).resolve()), camera=camera, frame_offset=frame_offset,
                        lengths=[int(n) for n in reader.lengths], keys=keys, goal_image=goal_image, schema=schema,
                        scale=scale, batch_size=batch_size, identity=identity, gpus=ray_options.actor_gpus,
                        cpus=ray_options.actor_cpus)
            items = [{"part": k, "episode": [c.episode for c in parts[k]], "start": [c.start for c in parts[k]],
                      "stop": [c.stop for c in parts[k]], "length": [c.length for c in parts[k]]} for k in todo]
            scored = ray_engine.map_parts(_ActorWork, work, items, {k: sum(_rows(c) for c in parts[k]) for k in todo},
                                          schema)
        else:
            goals = goal_embeddings(model, keys, goal_image)
            scored = ((k, score_part(model, reader, parts[k], goals, keys, schema, scale=scale, batch_size=batch_size,
                                     on_rows=bar.update)) for k in todo)
        for k, table in scored:
            with output_file(part_files[k]) as tmp:
                pq.write_table(table, tmp)
            if ray_engine is not None:
                bar.update(table.num_rows)
        bar.close()
        unwritten = [k for k in todo if not part_files[k].is_file()]
        if unwritten:  # (every part's rows come back whole, or the run raises: this would be a bug)
            raise RuntimeError(f"parts {unwritten} of {parts_dir} were not scored; run the command again to "
                               f"score them")
        if shard is not None:  # the merge's sign that this shard is whole
            atomic_write_json(parts_dir / _COMPLETE, {"parts": picked, "of": len(parts), "episodes": len(selected),
                                                      "frames": total_run})
            return {"frames": total_run, "transitions": int(sum(max(int(reader.lengths[e]) - 1, 0) for e in selected)),
                    "episodes": len(selected), "frames_this_run": total_run - done,
                    "seconds": time.perf_counter() - start_time, "file": None, "dataset": None, "videos": None,
                    "shard": shard, "parts": parts_dir}
    shard_of = {folder: f"{i}/{len(parts_dirs)}" for i, folder in enumerate(parts_dirs)} if merge else {}
    rewards_table = pa.concat_tables([_read_part(part_files[k], parts[k], reader, schema, shard_of.get(
        part_files[k].parent)) for k in sorted(part_files)])
    if out is not None:
        check_replaceable(out, "--out", overwrite=overwrite)  # (again: a file may have appeared meanwhile)
        with output_file(out) as tmp:
            pq.write_table(rewards_table, tmp)
    videos = None
    if into is not None:
        with naming_disk_full(into):
            videos = write_rewarded_dataset(reader.dataset, rewards_table, into, metadata, last_frame=last_frame,
                                            link_videos=link_videos)
    for path in parts_dirs:  # the outputs are whole: only the clean-up is left, which a rerun may finish
        atomic_write_json(path / _WRITTEN, {"out": None if out is None else str(out.resolve()),
                                            "into": None if into is None else str(Path(into).resolve())})
    for path in parts_dirs:
        shutil.rmtree(path)
    total = sum(int(n) for n in reader.lengths)
    return {"frames": total, "transitions": int(sum(max(int(n) - 1, 0) for n in reader.lengths)),
            "episodes": len(reader.lengths), "frames_this_run": total_run - done,
            "seconds": time.perf_counter() - start_time, "file": out, "dataset": into, "videos": videos,
            "shard": None, "parts": None}


_COMPLETE = "complete.json"
_WRITTEN = "written.json"  # in a parts folder whose outputs are written, so that only its removal is left


def _read_part(path: Path, part: list[Chunk], reader, schema, shard: str | None):
    """Part file `path` as a table of `schema`, checked to hold exactly the rows of `part` (its episodes'
    frames, in order): a part cut short, or one copied over another (rows twice, rows missing), is a
    SettingError naming the file and how to score it again (`shard`: "I/N", the shard it belongs to)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    again = ("remove it and run the command again: it scores that part again" if shard is None else
             "remove it and score shard " + shard + " again: run this command with {} " + shard + " in place of {} "
             "(it scores only the missing parts), then merge")
    settings = () if shard is None else ("shard", "merge")
    try:
        table = pq.read_table(path, schema=schema)
    except (pa.ArrowInvalid, OSError) as e:
        raise SettingError(literal(path) + ": unreadable part file, cut short or not written by this relabelling ("
                           + literal(e) + "); " + again, *settings) from None
    keys = schema.names[1:3] if "index" in schema.names else schema.names[:2]  # the episode and frame columns
    episodes = np.concatenate([np.full(_rows(c), reader.ids[c.episode], np.int64) for c in part])
    frames = np.concatenate([np.arange(c.start, c.start + _rows(c)) for c in part])
    got = [table.column(name).to_numpy() for name in keys]
    if table.num_rows != len(episodes) or not (np.array_equal(got[0], episodes) and np.array_equal(got[1], frames)):
        shown = sorted({int(e) for e in got[0]})
        raise SettingError(literal(path) + ": holds " + literal(table.num_rows) + " rows of episodes "
                           + literal(", ".join(map(str, shown[:6])) + (", ..." if len(shown) > 6 else ""))
                           + " where its part holds the " + literal(len(episodes)) + " rows of episodes "
                           + literal(", ".join(map(str, sorted({int(e) for e in episodes})))) + " (a part file "
                           "copied or changed by hand?); " + again, *settings)
    return table


def _shard_folders(target: Path) -> tuple[dict[int, set[int]], list[Path]]:
    """The shard folders of the relabelling that writes `target`: {N: {I, ...}} and their paths."""
    import re

    found: dict[int, set[int]] = {}
    paths = []
    pattern = re.compile(re.escape(target.name) + r"\.shard-(\d+)-of-(\d+)\.parts")
    for path in sorted(target.parent.glob(f"{glob.escape(target.name)}.shard-*-of-*.parts")):
        match = pattern.fullmatch(path.name)
        if match and path.is_dir():
            found.setdefault(int(match.group(2)), set()).add(int(match.group(1)))
            paths.append(path)
    return found, paths


def _finished_shards(target: Path, fingerprint: dict, flag: str, hold: contextlib.ExitStack, parts: int
                     ) -> tuple[dict[int, Path], dict, list[Path]]:
    """Every shard of the relabelling that writes `target`, locked, checked whole and of `fingerprint`'s
    settings (their numeric path: the first shard's, which the others must share): the file of each of
    the `parts` parts, the fingerprint with that numeric path, and the shards' folders."""
    found, _ = _shard_folders(target)
    example = f"--{flag} {target if flag == 'out' else target.name.removesuffix('.rewards.parquet')}"
    if not found:
        raise SettingError("no shards of " + literal(target) + " to merge (" + literal(target.name) + ".shard-I-of-N"
                           ".parts): score them first, each with the same flags and {} I/N", "shard")
    if len(found) > 1:
        counts = " and ".join(f"{n} ({len(found[n])} found)" for n in sorted(found))
        raise SettingError(literal(target) + " has shards of " + literal(counts) + " shards each: remove the "
                           "folders of the count not meant (" + literal(target.name) + ".shard-I-of-N.parts)", "shard")
    count = next(iter(found))
    missing = sorted(set(range(count)) - found[count])
    if missing:
        listed = ", ".join(f"{i}/{count}" for i in missing)
        written = next((p for p in (target, Path(str(target).removesuffix(".rewards.parquet"))) if p.exists()), None)
        raise SettingError(f"shard{'s' if len(missing) > 1 else ''} " + literal(listed) + " of " + literal(target)
                           + " missing: score " + ("it" if len(missing) == 1 else "them") + " with {} "
                           + literal(listed.split(", ")[0]) + " (and the same flags), then merge"
                           + ("" if written is None else "; " + literal(written) + " exists, so a merge may have "
                              "written it and been stopped while removing the shards' folders: then remove the "
                              "folders left (" + literal(target.name) + ".shard-*)"), "shard")
    files: dict[int, Path] = {}
    numeric = None
    for index in range(count):
        folder = shard_folder(target, index, count)
        name = f"shard {index}/{count}"
        manifest = folder / _MANIFEST
        saved = read_settings(manifest) if manifest.is_file() else None

        def check(_: Path, index=index, folder=folder, saved=saved, name=name, manifest=manifest) -> None:
            nonlocal numeric
            if saved is None:
                raise SettingError(literal(folder) + " holds no " + _MANIFEST + ": not a shard of this relabelling; "
                                   "remove it and score " + literal(name) + " again with {} " + f"{index}/{count}",
                                   "shard")
            numeric = numeric or {k: saved.get(k) for k in NUMERIC_PATH}
            check_settings(manifest, {**fingerprint, **numeric, "shard": f"{index}/{count}"},
                           holds=f"{name} of a relabelling", write=False,
                           remedy=f"merge with the flags the shards were scored with, or score {name} again (remove "
                                  f"{folder.name}); every shard must be scored from the same dataset, model, goal "
                                  f"and numeric path ({', '.join(NUMERIC_PATH)}: \"now\" is shard 0/{count}'s)")
            if not (folder / _COMPLETE).is_file():
                done = len(list(folder.glob("part-*.parquet")))
                raise SettingError(literal(name) + " of " + literal(target) + " is unfinished (" + literal(done)
                                   + " parts written): run it again with {} " + f"{index}/{count} to finish it, "
                                   "then merge", "shard")

        hold.enter_context(claimed_folder(folder, "relabel", "--" + flag, check=check,
                                          shown=f"{name} of {example} (its folder {folder}), being scored or merged",
                                          derived=f"the folder of {name} of {example}"))
        complete = read_settings(folder / _COMPLETE) or {}
        for k in complete.get("parts", []):
            files[int(k)] = folder / f"part-{int(k):05d}.parquet"
            if not files[int(k)].is_file():
                raise SettingError(literal(files[int(k)]) + " is missing from finished " + literal(name) + ": "
                                   "score it again with {} " + f"{index}/{count}", "shard")
    if sorted(files) != list(range(parts)):  # (the settings match, so this would be a bug or a hand edit)
        raise SettingError("the shards of " + literal(target) + " hold parts " + literal(sorted(files)) + " of "
                           + literal(parts) + ": score them again (remove their folders)", "shard")
    assert numeric is not None
    return files, {**fingerprint, **numeric}, [shard_folder(target, i, count) for i in range(count)]

def _remove_leftover_parts(into: Path) -> bool:
    """Remove the parts folder (or a merge's shard folders) a run left when it was stopped after writing
    `into` and before its clean-up; True when it did. Only a folder that is that run's (`_wrote_into`)
    goes: another run's resumable parts (an `--out INTO.rewards.parquet` run, whose parts folder is the
    same, stopped; a shard of one) and a folder in use are kept."""
    target = into.with_name(into.name + ".rewards.parquet")
    written: list = []  # what `into` says of its relabelling, read once, for folders an earlier version left
    removed = False
    for leftover in [target.with_name(target.name + ".parts"), *_shard_folders(target)[1]]:
        if not (leftover / _MANIFEST).is_file():
            continue
        try:
            with lock_folder(leftover, "relabel", "--into"):
                if _wrote_into(leftover, into, written):
                    shutil.rmtree(leftover)
                    removed = True
        except (ValueError, OSError, LookupError, TypeError):  # in use, or a record unreadable or not ours: keep it
            continue
    return removed


def _wrote_into(folder: Path, into: Path, written: list) -> bool:
    """Parts folder `folder` is the one whose run wrote dataset `into`. Its record says so (`written.json`,
    written once the outputs are whole). A folder an earlier version left has none; it is that run's when
    `into`'s reward metadata is of the folder's settings (source, weights, goal, units), the folder is
    whole (every frame's part; a shard's complete.json) and no part of it is newer than `into`'s data: an
    --out run of the same name shares the folder and its lock, so one stopped before `into` was written
    was resumed by that run, and one run after it wrote newer parts. `written`: [metadata, frames, time]
    of `into`, filled on first use."""
    import pyarrow.parquet as pq

    from .data import open_dataset

    record = read_settings(folder / _WRITTEN)
    if record is not None:
        return record.get("into") == str(into.resolve())
    settings = read_settings(folder / _MANIFEST) or {}
    if not written:
        files = data_files(open_dataset(into))
        written += [reward_metadata(files[0]), sum(pq.read_metadata(f).num_rows for f in files),
                    min(f.stat().st_mtime_ns for f in files)]
    meta, frames, when = written
    theirs = {"source": meta["source"]["path"], "weights": meta["model"]["weights_sha256"], "units": meta["units"],
              "text": meta["goal"]["text"], "image": meta["goal"]["image_sha256"],
              "frame_offset": meta["source"]["frame_offset"]}
    if any(settings.get(k, ...) != v for k, v in theirs.items()):
        return False
    parts = sorted(folder.glob("part-*.parquet"))
    whole = ((folder / _COMPLETE).is_file() if "shard" in settings
             else sum(pq.read_metadata(p).num_rows for p in parts) == frames)
    return whole and all(p.stat().st_mtime_ns <= when for p in [folder / _MANIFEST, *parts])


def _metadata_files(root: Path) -> tuple[dict, dict, list | None]:
    """The JSON metadata `write_rewarded_dataset` rewrites, read from dataset `root` with the readers'
    rules (`data.base.read_json`: a file that is no JSON text, such as a video linked in, is named): info.json,
    stats.json ({} where there is none) and v2.1's episodes_stats.jsonl rows (None where there is none)."""
    from .data.base import DatasetError, read_json, read_jsonl

    meta = root / "meta"
    info = read_json(meta / "info.json")
    stats = read_json(meta / "stats.json") if (meta / "stats.json").exists() else {}
    for name, value in (("info.json", info), ("stats.json", stats)):
        if not isinstance(value, dict) or (name == "info.json" and not isinstance(value.get("features"), dict)):
            raise DatasetError(f"{meta / name}: expected a JSON object" + (" with features" if name == "info.json"
                                                                          else " of feature -> statistics"))
    episode_stats = meta / "episodes_stats.jsonl"
    rows = read_jsonl(episode_stats, ("episode_index",)) if episode_stats.exists() else None
    return info, stats, rows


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
    root = Path(dataset.root).resolve()
    dataset_tree(root, set().union(*_own_files(dataset, root)))
    _metadata_files(root)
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


def _own_files(dataset, root: Path) -> tuple[set[Path], set[Path]]:
    """The files of LeRobot `dataset` (at `root`, resolved) that its metadata names, relative to `root`,
    links resolved: its data files (rewritten with the reward) and every camera's videos. A file is the
    dataset's own by where it is named, never by its name's suffix (a meta/notes.mp4 is no video)."""
    def inside(paths) -> set[Path]:
        resolved = (Path(p).resolve() for p in paths)
        return {p.relative_to(root) for p in resolved if root in p.parents}

    return inside(data_files(dataset)), inside(dataset.video_paths())


def dataset_tree(root: Path, own: set[Path] = frozenset()) -> tuple[list[Path], list[tuple[Path, str]]]:
    """A dataset's files and links, as `write_rewarded_dataset` copies them: every regular file (paths
    relative to `root`, links not followed; hidden trees such as .git left out) and every link with
    where it points, made relative. A link that leads out of the root, or nowhere, is refused, so no
    file from outside a dataset ends up in its copy (an archiver's rule). So is a hard link (a file with
    more than one name) among the files copied byte for byte: it cannot be told from a file of the
    dataset, and may be one from anywhere on the disk. Only the files the dataset's metadata names, `own`
    (relative paths, `_own_files`: its data files, rewritten, and its videos, which --link-videos itself
    hard-links), may be hard links."""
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
                names = path.stat().st_nlink
                if names > 1 and rel not in own:
                    raise SettingError(literal(path) + " is a hard link (one of " + literal(names) + " names of one "
                                       "file), which cannot be told from a file of the dataset and may be any file on "
                                       "the disk; {} copies it byte for byte, so give it a name of its own first (cp "
                                       "FILE FILE.own && mv FILE.own FILE), or remove it", "into")
                files.append(rel)
    dirs_linked = {rel for rel, _ in links}
    files = [f for f in files if not any(parent in dirs_linked for parent in f.parents)]
    return files, links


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
    rewritten, videos = _own_files(dataset, root)  # every camera's videos, not only the one read
    files, links = dataset_tree(root, rewritten | videos)
    videos &= set(files)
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
        # read from the source (errors name its files), written by rename: a link copied in is replaced, not
        # written through
        info, stats, episode_rows = _metadata_files(root)
        info["features"]["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
        if add_done:
            info["features"]["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
        atomic_write_text(tmp / "meta" / "info.json", json.dumps(info, indent=4) + "\n")
        totals = {name: to_json(aggregate(list(per.values()))) for name, per in per_episode.items()}
        atomic_write_text(tmp / "meta" / "stats.json", json.dumps({**stats, **totals}, indent=4) + "\n")
        if episode_rows is not None:  # v2.1
            lines = []
            for _, row in episode_rows:
                e = int(row["episode_index"])
                row.setdefault("stats", {}).update({name: to_json(per.get(e, empty))
                                                    for name, per in per_episode.items()})
                lines.append(json.dumps(row))
            atomic_write_text(tmp / "meta" / "episodes_stats.jsonl", "\n".join(lines) + "\n")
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
    """The .parquet file to write (unfinished work waits in OUT.parts/). A file there is replaced only when
    open-liv wrote it (an earlier relabelling's), else refused: see --overwrite."""
    overwrite: bool = False
    """Replace an --out file that open-liv did not write."""
    into: Optional[Path] = None
    """LeRobot datasets: a new dataset folder, a copy of --data (same version) with the reward as the
    feature next.reward and the feature next.done (True on each episode's last frame) where the source
    has none. The copy is independent of the source: videos are copied (a copy-on-write reflink where
    the file system has one, e.g. btrfs or XFS), links inside the dataset stay links, links out of it
    and hard links among the files copied as they are (all but the videos and data files its
    metadata names) are refused."""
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
    shard: Optional[str] = None
    """I/N: score only the I-th (from 0) of N runs of whole parts (of whole episodes), about equal in frames,
    into its own folder (OUT.shard-I-of-N.parts), for N machines or array tasks; then --merge."""
    merge: bool = False
    """Join the N finished shards (checked: all there, finished, of these flags and of the dataset as it is
    now) into --out / --into, as one run would write them."""
    engine: Literal["local", "ray"] = "local"
    """local: this process; ray: Ray Data actors, one model each (pip install 'open-liv[ray]')."""
    ray: tyro.conf.OmitArgPrefixes[RayOptions] = field(default_factory=RayOptions)
    part_frames: Optional[int] = None
    """Rows per part, of whole episodes: the unit of resumption and of a Ray task (default 16384)."""


def relabel(args: RelabelArgs) -> dict:
    """`liv relabel`: the flags checked, the model named and the outputs' folders checked before the model
    loads, then `relabel_dataset`; returns its result."""
    from .data.base import read_image

    if args.data.suffix == ".npz" and args.read.given():
        raise SettingError("{} and {} apply to datasets, not to a replay-buffer .npz", "camera", "frame_offset")
    root = None if args.data.suffix == ".npz" else dataset_root(args.data)
    for target, flag in ((args.out, "--out"), (args.into, "--into")):
        if target is not None:  # refused before a folder is made for it (in what it reads)
            if root is not None:
                _refuse_into_source(target, flag[2:], root)
            refuse_inputs(target, input_paths([args.weights, args.goal_image]), "relabel", flag)
            writable_dir(target.parent, flag)
    goal = None if args.goal_image is None else read_image(args.goal_image)
    return relabel_dataset(args.weights, args.data, args.out, into=args.into, text=args.text,
                           text_from_task=args.text_from_task, goal_image=goal, goal_image_path=args.goal_image,
                           units=args.units, batch_size=args.batch_size, camera=args.read.camera,
                           frame_offset=args.read.frame_offset, last_frame=args.last_frame,
                           link_videos=args.link_videos, shard=args.shard, merge=args.merge, engine=args.engine,
                           ray=args.ray, part_frames=args.part_frames, overwrite=args.overwrite)
