"""LeRobot datasets (v3.0 and v2.1), read with pyarrow and PyAV; no dependency on lerobot.

v3.0 keeps many episodes per mp4 and per parquet, located through `meta/episodes/*/*.parquet` and
the path templates of `meta/info.json`; a frame's picture is the video frame at
`from_timestamp + timestamp`, accepted within 1e-4 s as LeRobot does. v2.1 has one parquet and one
mp4 per episode, listed in `meta/episodes.jsonl`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .base import (
    DatasetError,
    Episode,
    Problem,
    VideoDataset,
    not_regular,
    read_json,
    read_jsonl,
    regular_file,
    resolve_inside,
)
from .video import decode_at_times

TOLERANCE_S = 1e-4
# Per-frame columns kept as episode fields, by the name the rest of open-liv uses.
FIELD_COLUMNS = {"action": "action", "observation.state": "state", "next.success": "success", "index": "index",
                 "next.reward": "reward"}
# The fields each path template of meta/info.json may use, by version.
TEMPLATE_FIELDS = {"v3": {"data_path": ("chunk_index", "file_index"),
                          "video_path": ("video_key", "chunk_index", "file_index")},
                   "v2": {"data_path": ("episode_chunk", "episode_index"),
                          "video_path": ("episode_chunk", "video_key", "episode_index")}}
# What each row of meta/episodes/*/*.parquet (v3.0) must hold, {key} being videos/<camera>.
V3_EPISODE_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index", "{key}/chunk_index",
                      "{key}/file_index", "{key}/from_timestamp")


def _as_int(value: Any, where: str, name: str) -> int:
    """A count or an index of the metadata (an integer, a whole float, or digits as a string)."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):  # bool is an int to Python
        return int(value)
    if isinstance(value, (float, np.floating)) and float(value).is_integer():
        return int(value)
    if isinstance(value, str) and value.strip().lstrip("-").isdigit():
        return int(value)
    raise DatasetError(f"{where}: {name} {value!r} is not an integer")


def _as_float(value: Any, where: str, name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        out = math.nan
    if isinstance(value, bool) or not math.isfinite(out):
        raise DatasetError(f"{where}: {name} {value!r} is not a finite number")
    return out


def _listed_tasks(value: Any, where: str) -> list[str]:
    """An episode's `tasks` (a list of strings, or absent); a lone string would read as its letters."""
    if value is None:
        return []
    if not isinstance(value, (list, tuple)) or not all(isinstance(t, str) for t in value):
        raise DatasetError(f"{where}: tasks {value!r} must be a list of strings")
    return list(value)


def _read_parquet(path: Path, columns: list[str] | None = None):
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(regular_file(path), columns=columns)
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: missing") from e
    except (pa.ArrowInvalid, OSError) as e:
        raise DatasetError(f"{path}: unreadable parquet ({e})") from e


def _column(table, name: str) -> np.ndarray:
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), col.type.list_size)
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        return np.asarray(col.to_pylist())
    return col.to_numpy(zero_copy_only=False)


def _tasks_v3(path: Path) -> list[str]:
    table = _read_parquet(path)
    names = table.column_names
    text_col = "task" if "task" in names else "__index_level_0__" if "__index_level_0__" in names else None
    if text_col is None or "task_index" not in names:
        raise DatasetError(f"{path}: expected a `task` (or pandas index) and a `task_index` column; got {names}")
    order = np.argsort(table.column("task_index").to_numpy())
    texts = table.column(text_col).to_pylist()
    return [texts[i] for i in order]


class LeRobotDataset(VideoDataset):
    """A local LeRobot dataset folder (v3.0 or v2.1) and one of its cameras."""

    format = "lerobot"

    def __init__(self, root: str | Path, camera: str | None = None):
        super().__init__(root)
        self._inside: set[Path] = set()  # paths found inside the root already (v3 files hold many episodes)
        info_path = self._path("meta/info.json")
        self.info = read_json(info_path)
        if not isinstance(self.info, dict):
            raise DatasetError(f"{info_path}: expected a JSON object (codebase_version, fps, features, "
                               f"data_path, video_path); got {type(self.info).__name__}")
        self.version = str(self.info.get("codebase_version", ""))
        if not (self.version.startswith("v3") or self.version.startswith("v2")):
            raise DatasetError(f"{info_path}: unsupported codebase_version {self.version!r} "
                               f"(v3.0 and v2.1 are read)")
        self.format = f"lerobot-{self.version}"
        self._templates = {}
        for key in ("data_path", "video_path"):
            template = self.info.get(key)
            if not isinstance(template, str) or not template:
                raise DatasetError(f"{info_path}: no `{key}` path template (a string using "
                                   f"{', '.join('{' + f + '}' for f in TEMPLATE_FIELDS[self.version[:2]][key])})")
            self._templates[key] = template
        features = self.info.get("features", {})
        if not isinstance(features, dict):
            raise DatasetError(f"{info_path}: `features` must be an object of name -> feature; got "
                               f"{type(features).__name__}")
        for k, f in features.items():
            if not isinstance(f, dict):
                raise DatasetError(f"{info_path}: feature {k!r} must be an object (dtype, shape, ...); got {f!r}")
        self.cameras = [k for k, f in features.items() if f.get("dtype") == "video"]
        if not self.cameras:
            raise DatasetError(f"{self.root}: no video feature in meta/info.json (image features are not read)")
        if camera is None:
            camera = self.cameras[0]
        elif camera not in self.cameras:
            raise DatasetError(f"{self.root}: unknown camera key {camera!r}; this dataset has "
                               f"{', '.join(self.cameras)}")
        self.camera = camera
        fps = self.info.get("fps")
        try:
            self._fps = float(fps) if not isinstance(fps, bool) else math.nan
        except (TypeError, ValueError):
            self._fps = math.nan
        if not (math.isfinite(self._fps) and self._fps > 0):
            raise DatasetError(f"{info_path}: fps {fps!r} is not a positive number; give the frames per second, "
                               f"e.g. \"fps\": 30")
        self._bad_timing: dict[int, str] = {}  # episode -> why its frames cannot be located in its mp4
        self._video_paths: list[Path] = []
        self._video_values: list[dict[str, dict]] = []  # per episode: camera -> its video_path's template values
        self.data_paths: list[Path] = []
        """The data parquet of each episode (as its template names it; files repeat for episodes they share)."""
        self._video_offsets: list[float] = []
        self._timestamps: list[np.ndarray] = []
        self._frame_tasks: list[np.ndarray] = []
        if self.version.startswith("v3"):
            self._open_v3()
        else:
            self._open_v2()
        for ep, path in zip(self.episodes, self._video_paths):
            kind = not_regular(path)
            if kind is not None:
                self.problems.append(Problem(f"{kind}, not a regular video file", str(path), ep.index))
            elif not path.is_file():
                self.problems.append(Problem("video file missing", str(path), ep.index))

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def render_info(self) -> dict:
        """The camera feature's `info` in meta/info.json (how its frames were made, e.g. render.goal_marker)."""
        info = self.info["features"][self.camera].get("info")
        return dict(info) if isinstance(info, dict) else {}

    def _path(self, relative: str | Path, what: str = "") -> Path:
        """root / `relative` (a file the dataset names), checked to lie inside the root, links resolved."""
        path = self.root / relative
        if path not in self._inside:
            resolve_inside(self.root, path, what)
            self._inside.add(path)
        return path

    def _template_path(self, key: str, episode: int, **values) -> Path:
        """The file that template `key` of meta/info.json (data_path, video_path) names for `episode`, checked
        to lie inside the root; str.format errors (`{0}`, `{camera}`, a bad format spec) name the template."""
        template, fields = self._templates[key], TEMPLATE_FIELDS[self.version[:2]][key]
        try:
            relative = template.format(**values)
        except (KeyError, IndexError, ValueError, AttributeError, TypeError) as e:
            usable = ", ".join("{" + f + "}" for f in fields)
            raise DatasetError(f"{self.root / 'meta/info.json'}: {key} {template!r} cannot be filled "
                               f"({type(e).__name__}: {e}); it may use {usable}") from None
        return self._path(relative, f"episode {episode}, {key} in meta/info.json")

    # --- v3.0 -----------------------------------------------------------------------------------
    def _open_v3(self) -> None:
        meta = self._path("meta")
        self.tasks = _tasks_v3(self._path("meta/tasks.parquet"))
        episode_files = sorted((meta / "episodes").glob("*/*.parquet"))
        if not episode_files:
            raise DatasetError(f"{meta / 'episodes'}: no episode parquet files")
        key = f"videos/{self.camera}"
        needed = [c.format(key=key) for c in V3_EPISODE_COLUMNS]
        rows: list[tuple[Path, dict]] = []
        for path in episode_files:
            table = _read_parquet(self._path(path.relative_to(self.root)))
            missing = [c for c in needed if c not in table.column_names]
            if missing and table.num_rows:  # a dataset closed without episodes writes a file without columns
                raise DatasetError(f"{path}: missing columns {missing} (LeRobot v3.0 episode metadata needs "
                                   f"{', '.join(needed)})")
            for row in table.to_pylist():
                empty = [c for c in needed if row[c] is None]
                if empty:
                    raise DatasetError(f"{path}: episode {row['episode_index']}: no value for {', '.join(empty)}")
                rows.append((path, row))
        rows.sort(key=lambda r: _as_int(r[1]["episode_index"], str(r[0]), "episode_index"))
        data_cache: dict[Path, dict[int, dict[str, np.ndarray]]] = {}
        for path, row in rows:
            ep = int(row["episode_index"])
            where = f"{path}: episode {ep}"
            num = {c: _as_int(row[c], where, c) for c in needed if not c.endswith("from_timestamp")}
            data_path = self._template_path("data_path", ep, chunk_index=num["data/chunk_index"],
                                            file_index=num["data/file_index"])
            if data_path not in data_cache:
                data_cache = {data_path: self._data_by_episode(data_path)}  # files hold episodes in order
            columns = data_cache[data_path].get(ep)
            video_path = self._template_path("video_path", ep, video_key=self.camera,
                                             chunk_index=num[f"{key}/chunk_index"], file_index=num[f"{key}/file_index"])
            from_ts = _as_float(row[f"{key}/from_timestamp"], where, f"{key}/from_timestamp")
            self._add_episode(ep, num["length"], columns, data_path, video_path, from_ts,
                              _listed_tasks(row.get("tasks"), where), row.get("open_liv/kind"))
            self._video_values.append({camera: {"chunk_index": row.get(f"videos/{camera}/chunk_index"),
                                                "file_index": row.get(f"videos/{camera}/file_index")}
                                       for camera in self.cameras})
            to_ts = row.get(f"{key}/to_timestamp")
            if to_ts is not None and columns is not None and len(columns["timestamp"]) and ep not in self._bad_timing:
                last = from_ts + float(columns["timestamp"][-1])
                if last > float(to_ts) + TOLERANCE_S:
                    self.problems.append(Problem(f"last frame at {last:.4f} s lies past to_timestamp {to_ts:.4f} s",
                                                 str(video_path), ep))

    def _data_by_episode(self, path: Path) -> dict[int, dict[str, np.ndarray]]:
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            names = pq.read_schema(regular_file(path)).names
        except FileNotFoundError:
            return {}
        except (pa.ArrowInvalid, OSError) as e:
            raise DatasetError(f"{path}: unreadable parquet ({e})") from e
        wanted = ["episode_index", "timestamp", "task_index"] + [c for c in FIELD_COLUMNS if c in names]
        missing = [c for c in ("episode_index", "timestamp") if c not in names]
        if missing:
            raise DatasetError(f"{path}: missing columns {missing}")
        table = _read_parquet(path, [c for c in wanted if c in names])
        episode_of = table.column("episode_index").to_numpy()
        columns = {c: _column(table, c) for c in table.column_names}
        out = {}
        for ep in np.unique(episode_of):
            rows = np.flatnonzero(episode_of == ep)
            out[int(ep)] = {c: v[rows] for c, v in columns.items()}
        return out

    # --- v2.1 -----------------------------------------------------------------------------------
    def _open_v2(self) -> None:
        tasks_path, episodes_path = self._path("meta/tasks.jsonl"), self._path("meta/episodes.jsonl")
        tasks = []
        for n, row in read_jsonl(tasks_path, ("task_index", "task")):
            if not isinstance(row["task"], str):
                raise DatasetError(f"{tasks_path}: line {n}: task {row['task']!r} is not a string")
            tasks.append((_as_int(row["task_index"], f"{tasks_path}: line {n}", "task_index"), row["task"]))
        self.tasks = [task for _, task in sorted(tasks, key=lambda t: t[0])]
        info_path = self.root / "meta/info.json"
        chunks_size = _as_int(self.info.get("chunks_size", 1000), str(info_path), "chunks_size")
        if chunks_size <= 0:
            raise DatasetError(f"{info_path}: chunks_size {chunks_size} must be positive (LeRobot writes 1000)")
        for n, row in read_jsonl(episodes_path, ("episode_index", "length")):
            where = f"{episodes_path}: line {n}"
            ep = _as_int(row["episode_index"], where, "episode_index")
            chunk = ep // chunks_size
            data_path = self._template_path("data_path", ep, episode_chunk=chunk, episode_index=ep)
            video_path = self._template_path("video_path", ep, episode_chunk=chunk, video_key=self.camera,
                                             episode_index=ep)
            columns = self._data_by_episode(data_path).get(ep)
            self._add_episode(ep, _as_int(row["length"], where, "length"), columns, data_path, video_path, 0.0,
                              _listed_tasks(row.get("tasks"), where))
            self._video_values.append({camera: {"episode_chunk": chunk, "episode_index": ep}
                                       for camera in self.cameras})

    # --- shared ---------------------------------------------------------------------------------
    def _add_episode(self, ep: int, length: int, columns: dict | None, data_path: Path, video_path: Path,
                     offset: float, listed_tasks: list[str], kind: str | None = None) -> None:
        if ep != len(self.episodes):
            raise DatasetError(f"{self.root}: episode indices must run 0..N-1 in order; found {ep} after "
                               f"{len(self.episodes) - 1}")
        source = str(video_path)
        if columns is None:
            self.problems.append(Problem("no rows in the data parquet", str(data_path), ep))
            columns = {"timestamp": np.arange(length) / self._fps}
        elif len(columns["timestamp"]) != length:
            self.problems.append(Problem(f"metadata says {length} frames, data parquet has "
                                         f"{len(columns['timestamp'])}", str(data_path), ep))
            length = min(length, len(columns["timestamp"]))
        timestamps = np.asarray(columns["timestamp"], dtype=np.float64)[:length]
        expected = np.arange(length) / self._fps
        # a frame's picture is the mp4 frame at its timestamp: a timestamp that is not a number, or that does not
        # come after the one before, locates no frame (decoding needs times in order); reads of it are refused
        not_finite = np.flatnonzero(~np.isfinite(timestamps))
        going_back = np.flatnonzero(np.diff(timestamps) <= 0) + 1
        if len(not_finite):
            self._bad_timing[ep] = f"timestamp is {timestamps[not_finite[0]]} at frame {not_finite[0]}"
        elif len(going_back):
            k = going_back[0]
            self._bad_timing[ep] = (f"timestamps do not increase: frame {k} at {timestamps[k]:.4f} s after "
                                    f"{timestamps[k - 1]:.4f} s")
        if ep in self._bad_timing:
            self.problems.append(Problem(self._bad_timing[ep], str(data_path), ep))
        elif length and np.abs(timestamps - expected).max() > TOLERANCE_S:
            worst = int(np.abs(timestamps - expected).argmax())
            self.problems.append(Problem(f"timestamps do not match fps {self._fps:g}: frame {worst} at "
                                         f"{timestamps[worst]:.4f} s, expected {expected[worst]:.4f} s",
                                         str(data_path), ep))
        task_ids = columns.get("task_index")
        if task_ids is not None:
            task_ids = np.asarray(task_ids, dtype=np.int64)[:length]
            unknown = task_ids[(task_ids < 0) | (task_ids >= len(self.tasks))]
            if len(unknown):
                self.problems.append(Problem(f"task_index {int(unknown[0])} not in meta/tasks", str(data_path), ep))
                task_ids = None
        if task_ids is not None and length:
            text = self.tasks[int(task_ids[-1])]
        else:
            text = listed_tasks[0] if listed_tasks else ""
        if not text.strip():
            self.problems.append(Problem("empty or missing task text", str(data_path), ep))
        fields = {name: np.asarray(columns[col])[:length] for col, name in FIELD_COLUMNS.items() if col in columns}
        self.episodes.append(Episode(ep, length, text, source, fields, kind))
        self._video_paths.append(video_path)
        self.data_paths.append(data_path)
        self._video_offsets.append(offset)
        self._timestamps.append(timestamps)
        self._frame_tasks.append(task_ids)

    def text_at(self, episode: int, frame: int) -> str:
        task_ids = self._frame_tasks[episode]
        return self.episodes[episode].text if task_ids is None else self.tasks[int(task_ids[frame])]

    def video_time(self, episode: int, frame: int) -> float:
        """Where frame `frame` of `episode` lies in its mp4 (seconds)."""
        return self._video_offsets[episode] + float(self._timestamps[episode][frame])

    def video_path(self, episode: int) -> Path:
        return self._video_paths[episode]

    def video_paths(self) -> list[Path]:
        """Every camera's video of every episode, as meta/info.json's video_path names them (the reader
        decodes only `camera`'s): the dataset's own videos, told by where they are named, not by their
        suffix. A camera whose file cannot be named (no index for it, a path out of the root) adds none."""
        paths = []
        for ep, cameras in enumerate(self._video_values):
            for camera, values in cameras.items():
                try:
                    if camera == self.camera:  # (named and checked when opened)
                        paths.append(self._video_paths[ep])
                        continue
                    values = {k: _as_int(v, f"episode {ep}", k) for k, v in values.items()}
                    paths.append(self._template_path("video_path", ep, video_key=camera, **values))
                except DatasetError:
                    continue
        return list(dict.fromkeys(paths))

    def _read_unique(self, episode: int, indices: list[int]) -> list[np.ndarray]:
        if episode in self._bad_timing:
            raise DatasetError(f"{self.data_paths[episode]}: episode {episode}: {self._bad_timing[episode]}; "
                               f"fix the data parquet's timestamps (frame k at k / fps)")
        times = [self.video_time(episode, i) for i in indices]
        try:
            return decode_at_times(self._video_paths[episode], times, TOLERANCE_S)
        except DatasetError as e:
            raise DatasetError(f"episode {episode}: {e}") from e
