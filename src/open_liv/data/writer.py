"""Writing LeRobot v3.0 datasets (the layout LeRobot itself writes), with pyarrow and PyAV.

Episodes go back to back into one mp4 per camera file and one parquet per data file; a new file
starts past a size limit (or an episode count). Each camera file is one continuous short-GOP h264
stream, so an episode's `from_timestamp` is exactly the running duration of the file before it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from ..jobs import atomic_write_json
from .stats import FrameStats, aggregate, to_json, vector_stats

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


class _VideoFile:
    """One open mp4 receiving frames at a fixed rate."""

    def __init__(self, path: Path, fps: int, width: int, height: int, codec: str, gop: int, crf: int):
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.container = av.open(str(path), mode="w")
        options = {"g": str(gop), "crf": str(crf)}
        self.stream = self.container.add_stream(codec, rate=fps, options=options)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        self.frames = 0

    def write(self, frames: np.ndarray) -> None:
        import av

        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = self.frames
            for packet in self.stream.encode(frame):
                self.container.mux(packet)
            self.frames += 1

    def size_mb(self) -> float:
        return self.path.stat().st_size / 1e6 if self.path.exists() else 0.0

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


class LeRobotWriter:
    """Write a LeRobot v3.0 dataset: `add_episode(...)` per episode, then `close()`.

    Per frame it stores the camera image (as video), and optionally `observation.state`, `action`
    and `next.success`; the task string of the episode goes to `meta/tasks.parquet`.
    """

    def __init__(self, root: str | Path, *, fps: int, camera: str = "observation.images.corner",
                 state_dim: int | None = None, action_dim: int | None = None, success: bool = False,
                 codec: str = "libx264", gop: int = 2, crf: int = 23, chunks_size: int = 1000,
                 data_file_mb: float = 100.0, video_file_mb: float = 200.0,
                 max_episodes_per_file: int | None = None, robot_type: str | None = None,
                 video_info: dict | None = None):
        self.root = Path(root)
        if (self.root / "meta" / "info.json").exists():
            raise FileExistsError(f"{self.root}: a dataset is already there")
        self.fps, self.camera = int(fps), camera
        self.state_dim, self.action_dim, self.with_success = state_dim, action_dim, success
        self.codec, self.gop, self.crf = codec, gop, crf
        self.chunks_size, self.data_file_mb, self.video_file_mb = chunks_size, data_file_mb, video_file_mb
        self.max_episodes_per_file, self.robot_type = max_episodes_per_file, robot_type
        self.video_info = dict(video_info or {})  # extra keys of the camera feature's "info" (how it was rendered)
        self.tasks: dict[str, int] = {}
        self.episode_rows: list[dict] = []
        self.total_frames = 0
        self.shape: tuple[int, int] | None = None
        self._data_loc, self._video_loc = (0, 0), (0, 0)
        self._data_rows: list[dict] = []
        self._data_episodes = 0
        self._video: _VideoFile | None = None
        self._video_episodes = 0
        self._episode_stats: list[dict[str, dict]] = []  # per episode, per feature (meta/stats.json at close)

    # --- files ----------------------------------------------------------------------------------
    def _data_path(self) -> Path:
        return self.root / DATA_PATH.format(chunk_index=self._data_loc[0], file_index=self._data_loc[1])

    def _flush_data(self) -> None:  # the rows of one data file, episodes in order
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self._data_rows:
            return
        columns: dict[str, pa.Array] = {}
        names = self._data_rows[0].keys()
        for name in names:
            values = [r[name] for r in self._data_rows]
            if name in ("observation.state", "action"):
                flat = np.asarray(values, dtype=np.float32)
                columns[name] = pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), flat.shape[1])
            elif name == "timestamp":
                columns[name] = pa.array(values, type=pa.float32())
            elif name == "next.success":
                columns[name] = pa.array(values, type=pa.bool_())
            else:
                columns[name] = pa.array(values, type=pa.int64())
        path = self._data_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
        self._data_rows = []

    def _rotate(self, kind: str, next_frames: int) -> None:
        """Start a new data or video file when this episode would push the current one past its limit."""
        if kind == "data":
            row_mb = (48 + 4 * ((self.state_dim or 0) + (self.action_dim or 0))) / 1e6  # uncompressed estimate
            full = self._data_episodes and (
                (len(self._data_rows) + next_frames) * row_mb >= self.data_file_mb
                or (self.max_episodes_per_file and self._data_episodes >= self.max_episodes_per_file))
            if full:
                self._flush_data()
                self._data_loc, self._data_episodes = _next_file(*self._data_loc, self.chunks_size), 0
        elif self._video is not None:
            per_frame = self._video.size_mb() / max(self._video.frames, 1)
            full = self._video_episodes and (
                self._video.size_mb() + per_frame * next_frames >= self.video_file_mb
                or (self.max_episodes_per_file and self._video_episodes >= self.max_episodes_per_file))
            if full:
                self._video.close()
                self._video, self._video_episodes = None, 0
                self._video_loc = _next_file(*self._video_loc, self.chunks_size)

    # --- episodes -------------------------------------------------------------------------------
    def add_episode(self, frames: np.ndarray, task: str, *, state: np.ndarray | None = None,
                    action: np.ndarray | None = None, success: Sequence[bool] | None = None,
                    kind: str | None = None) -> int:
        """Append one episode: uint8 (T,H,W,3) frames, its task text and per-frame fields. `kind` (how the
        episode was made, e.g. expert / random / other-expert) goes into the episode metadata as
        `open_liv/kind`, which `Episode.kind` reads back."""
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
            raise ValueError(f"frames must be non-empty uint8 (T,H,W,3); got {frames.dtype} {frames.shape}")
        if not task.strip():
            raise ValueError("task text is empty")
        if self.shape is None:
            self.shape = frames.shape[1:3]
        elif frames.shape[1:3] != self.shape:
            raise ValueError(f"frames are {frames.shape[1:3]}, earlier episodes {self.shape}")
        n = len(frames)
        for name, values, width in (("state", state, self.state_dim), ("action", action, self.action_dim)):
            if (values is None) != (width is None) or (values is not None and np.shape(values) != (n, width)):
                raise ValueError(f"{name} must be ({n}, {width}) for this writer; got "
                                 f"{None if values is None else np.shape(values)}")
        if (success is None) == self.with_success:
            raise ValueError("success flags must be given for every episode iff the writer has success=True")

        self._rotate("data", n)
        self._rotate("video", n)
        if self._video is None:
            path = self.root / VIDEO_PATH.format(video_key=self.camera, chunk_index=self._video_loc[0],
                                                 file_index=self._video_loc[1])
            self._video = _VideoFile(path, self.fps, self.shape[1], self.shape[0], self.codec, self.gop, self.crf)
        from_ts = self._video.frames / self.fps
        self._video.write(frames)
        task_index = self.tasks.setdefault(task, len(self.tasks))
        episode = len(self.episode_rows)
        for i in range(n):
            row = {}
            if state is not None:
                row["observation.state"] = state[i]
            if action is not None:
                row["action"] = action[i]
            if success is not None:
                row["next.success"] = bool(success[i])
            row.update({"timestamp": i / self.fps, "frame_index": i, "episode_index": episode,
                        "index": self.total_frames + i, "task_index": task_index})
            self._data_rows.append(row)
        frame_stats = FrameStats()
        frame_stats.update(frames)
        columns = {"timestamp": np.arange(n) / self.fps, "frame_index": np.arange(n),
                   "episode_index": np.full(n, episode), "index": self.total_frames + np.arange(n),
                   "task_index": np.full(n, task_index), "observation.state": state, "action": action,
                   "next.success": None if success is None else np.asarray(success, np.float64)}
        self._episode_stats.append({self.camera: frame_stats.stats(), **{
            name: vector_stats(values) for name, values in columns.items() if values is not None}})
        self.episode_rows.append({
            "episode_index": episode, "tasks": [task], "length": n,
            "data/chunk_index": self._data_loc[0], "data/file_index": self._data_loc[1],
            "dataset_from_index": self.total_frames, "dataset_to_index": self.total_frames + n,
            f"videos/{self.camera}/chunk_index": self._video_loc[0],
            f"videos/{self.camera}/file_index": self._video_loc[1],
            f"videos/{self.camera}/from_timestamp": from_ts,
            f"videos/{self.camera}/to_timestamp": from_ts + n / self.fps,
            "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            **({} if kind is None else {"open_liv/kind": str(kind)}),
        })
        self.total_frames += n
        self._data_episodes += 1
        self._video_episodes += 1
        return episode

    def close(self) -> Path:
        """Finish the open files and write the metadata; returns the dataset root."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        self._flush_data()
        if self._video is not None:
            self._video.close()
            self._video = None
        meta = self.root / "meta"
        (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episode_rows), self.root / EPISODES_PATH.format(chunk_index=0,
                                                                                                  file_index=0))
        self._write_tasks(meta / "tasks.parquet")
        features = self._episode_stats[0] if self._episode_stats else {}
        atomic_write_json(meta / "stats.json", {name: to_json(aggregate([e[name] for e in self._episode_stats]))
                                                for name in features}, indent=4)
        info = self._info()
        atomic_write_json(meta / "info.json", info, indent=4)  # last: a dataset without info.json is visibly unfinished
        return self.root

    def _write_tasks(self, path: Path) -> None:
        """tasks.parquet as pandas writes it: the task strings are the index, named `task`."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        names = sorted(self.tasks, key=self.tasks.get)
        table = pa.table({"task_index": pa.array([self.tasks[t] for t in names], pa.int64()),
                          "task": pa.array(names, pa.string())})
        pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None}], "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.0"}
        pq.write_table(table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()}), path)

    def _info(self) -> dict:
        h, w = self.shape or (0, 0)
        features: dict[str, dict] = {
            self.camera: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                          "info": {"video.height": h, "video.width": w, "video.codec": "h264" if "264" in self.codec
                                   else self.codec, "video.pix_fmt": "yuv420p", "video.is_depth_map": False,
                                   "video.fps": self.fps, "video.channels": 3, "video.g": self.gop,
                                   "video.crf": self.crf, "has_audio": False, **self.video_info}}}
        if self.state_dim:
            features["observation.state"] = {"dtype": "float32", "shape": [self.state_dim], "names": None}
        if self.action_dim:
            features["action"] = {"dtype": "float32", "shape": [self.action_dim], "names": None}
        if self.with_success:
            features["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
        for name, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                            ("index", "int64"), ("task_index", "int64")):
            features[name] = {"dtype": dtype, "shape": [1], "names": None}
        episodes = len(self.episode_rows)
        return {"codebase_version": "v3.0", "robot_type": self.robot_type, "total_episodes": episodes,
                "total_frames": self.total_frames, "total_tasks": len(self.tasks), "chunks_size": self.chunks_size,
                "data_files_size_in_mb": self.data_file_mb, "video_files_size_in_mb": self.video_file_mb,
                "fps": self.fps, "splits": {"train": f"0:{episodes}"} if episodes else {},
                "data_path": DATA_PATH, "video_path": VIDEO_PATH, "features": features}
