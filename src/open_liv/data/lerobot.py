"""LeRobot datasets (v3.0 and v2.1), read with pyarrow and PyAV; no dependency on lerobot.

v3.0 keeps many episodes per mp4 and per parquet, located through `meta/episodes/*/*.parquet` and
the path templates of `meta/info.json`; a frame's picture is the video frame at
`from_timestamp + timestamp`, accepted within 1e-4 s as LeRobot does. v2.1 has one parquet and one
mp4 per episode, listed in `meta/episodes.jsonl`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .base import DatasetError, Episode, Problem, VideoDataset
from .video import decode_at_times

TOLERANCE_S = 1e-4
# Per-frame columns kept as episode fields, by the name the rest of open-liv uses.
FIELD_COLUMNS = {"action": "action", "observation.state": "state", "next.success": "success", "index": "index",
                 "next.reward": "reward"}


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: missing") from e
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e


def _read_parquet(path: Path, columns: list[str] | None = None):
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, columns=columns)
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
        self.info = _read_json(self.root / "meta" / "info.json")
        self.version = str(self.info.get("codebase_version", ""))
        if not (self.version.startswith("v3") or self.version.startswith("v2")):
            raise DatasetError(f"{self.root / 'meta/info.json'}: unsupported codebase_version {self.version!r} "
                               f"(v3.0 and v2.1 are read)")
        self.format = f"lerobot-{self.version}"
        features = self.info.get("features", {})
        self.cameras = [k for k, f in features.items() if f.get("dtype") == "video"]
        if not self.cameras:
            raise DatasetError(f"{self.root}: no video feature in meta/info.json (image features are not read)")
        if camera is None:
            camera = self.cameras[0]
        elif camera not in self.cameras:
            raise DatasetError(f"{self.root}: unknown camera key {camera!r}; this dataset has "
                               f"{', '.join(self.cameras)}")
        self.camera = camera
        self._fps = float(self.info.get("fps") or 0)
        if self._fps <= 0:
            raise DatasetError(f"{self.root / 'meta/info.json'}: fps missing or not positive")
        self._video_paths: list[Path] = []
        self._video_offsets: list[float] = []
        self._timestamps: list[np.ndarray] = []
        self._frame_tasks: list[np.ndarray] = []
        if self.version.startswith("v3"):
            self._open_v3()
        else:
            self._open_v2()
        for ep, path in zip(self.episodes, self._video_paths):
            if not path.is_file():
                self.problems.append(Problem("video file missing", str(path), ep.index))

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def render_info(self) -> dict:
        """The camera feature's `info` in meta/info.json (how its frames were made, e.g. render.goal_marker)."""
        return dict(self.info.get("features", {}).get(self.camera, {}).get("info") or {})

    # --- v3.0 -----------------------------------------------------------------------------------
    def _open_v3(self) -> None:
        import pyarrow as pa

        meta = self.root / "meta"
        self.tasks = _tasks_v3(meta / "tasks.parquet")
        episode_files = sorted((meta / "episodes").glob("*/*.parquet"))
        if not episode_files:
            raise DatasetError(f"{meta / 'episodes'}: no episode parquet files")
        table = pa.concat_tables([_read_parquet(p) for p in episode_files], promote_options="default")
        rows = sorted(table.to_pylist(), key=lambda r: r["episode_index"])
        key = f"videos/{self.camera}"
        data_cache: dict[Path, dict[int, dict[str, np.ndarray]]] = {}
        for row in rows:
            ep = int(row["episode_index"])
            data_path = self.root / self.info["data_path"].format(chunk_index=row["data/chunk_index"],
                                                                  file_index=row["data/file_index"])
            if data_path not in data_cache:
                data_cache = {data_path: self._data_by_episode(data_path)}  # files hold episodes in order
            columns = data_cache[data_path].get(ep)
            video_path = self.root / self.info["video_path"].format(
                video_key=self.camera, chunk_index=row[f"{key}/chunk_index"], file_index=row[f"{key}/file_index"])
            self._add_episode(ep, int(row["length"]), columns, data_path, video_path,
                              float(row[f"{key}/from_timestamp"]), list(row.get("tasks") or []),
                              row.get("open_liv/kind"))
            to_ts = row.get(f"{key}/to_timestamp")
            if to_ts is not None and columns is not None and len(columns["timestamp"]):
                last = float(row[f"{key}/from_timestamp"]) + float(columns["timestamp"][-1])
                if last > float(to_ts) + TOLERANCE_S:
                    self.problems.append(Problem(f"last frame at {last:.4f} s lies past to_timestamp {to_ts:.4f} s",
                                                 str(video_path), ep))

    def _data_by_episode(self, path: Path) -> dict[int, dict[str, np.ndarray]]:
        import pyarrow.parquet as pq

        try:
            names = pq.read_schema(path).names
        except FileNotFoundError:
            return {}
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
        meta = self.root / "meta"
        tasks = [json.loads(line) for line in self._lines(meta / "tasks.jsonl")]
        self.tasks = [t["task"] for t in sorted(tasks, key=lambda t: t["task_index"])]
        chunks_size = int(self.info.get("chunks_size", 1000))
        for line in self._lines(meta / "episodes.jsonl"):
            row = json.loads(line)
            ep = int(row["episode_index"])
            chunk = ep // chunks_size
            data_path = self.root / self.info["data_path"].format(episode_chunk=chunk, episode_index=ep)
            video_path = self.root / self.info["video_path"].format(episode_chunk=chunk, video_key=self.camera,
                                                                    episode_index=ep)
            columns = self._data_by_episode(data_path).get(ep)
            self._add_episode(ep, int(row["length"]), columns, data_path, video_path, 0.0, list(row.get("tasks") or []))

    @staticmethod
    def _lines(path: Path) -> list[str]:
        try:
            return [line for line in path.read_text().splitlines() if line.strip()]
        except FileNotFoundError as e:
            raise DatasetError(f"{path}: missing") from e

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
        if length and np.abs(timestamps - expected).max() > TOLERANCE_S:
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

    def _read_unique(self, episode: int, indices: list[int]) -> list[np.ndarray]:
        times = [self.video_time(episode, i) for i in indices]
        try:
            return decode_at_times(self._video_paths[episode], times, TOLERANCE_S)
        except DatasetError as e:
            raise DatasetError(f"episode {episode}: {e}") from e
