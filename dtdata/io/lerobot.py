"""A LeRobot dataset (format v3.0) on disk, written an episode at a time: LeRobot's own loader
(`LeRobotDataset(repo_id, root=DIR)`) reads it.

Layout (LeRobot's `datasets/utils.py`): `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet`,
`meta/episodes/chunk-000/file-000.parquet` and `data/chunk-XXX/file-XXX.parquet`, a new data file once one
passes `data_files_size_in_mb`. Camera frames are LeRobot image features: PNG bytes in the data files
(`struct<bytes, path>`, as Hugging Face `datasets.Image` stores them), exactly as the store holds them; or
video features (dtype "video"): AV1 mp4 files under `videos/`, not in the data files (io/lerobot_video.py).

Statistics are computed while writing, in bounded memory, of the dataset (`meta/stats.json`) and of each episode
(`stats/<feature>/<stat>` columns of `meta/episodes`, as LeRobot's writer adds them): min, max, mean, std
(population) and count exactly;
the quantiles q01..q99 of a low-dim feature from a uniform reservoir of at most `RESERVOIR_ROWS` frames
(exact when the dataset is no longer), those of an image or video feature exactly, from per-channel histograms
of its 256 levels (of the frames as the store holds them, before any encoding, as LeRobot computes them).
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dtdata.io import lerobot_video

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_SIZE_IN_MB = 100
VIDEO_FILE_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
RESERVOIR_ROWS = 50_000
#: the columns LeRobot adds to every frame
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
#: feature dtypes of camera frames, uint8 [N, H, W, C]
FRAME_DTYPES = ("image", "video")


@dataclass(frozen=True)
class Feature:
    """One entry of info.json's `features`: dtype "float32", "int64", "bool", "image" or "video"; shape; names."""

    dtype: str
    shape: tuple[int, ...]
    names: list[str] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"dtype": self.dtype, "shape": list(self.shape), "names": self.names}

    @property
    def is_frames(self) -> bool:
        return self.dtype in FRAME_DTYPES

    @property
    def arrow_type(self) -> pa.DataType:
        """As Hugging Face `datasets` stores the feature (LeRobot reads the data files through it)."""
        if self.dtype == "image":
            return IMAGE_TYPE
        value = pa.from_numpy_dtype(np.dtype(self.dtype))
        return value if self.shape == (1,) else pa.list_(pa.field("element", value), self.shape[0])

    def hf_dict(self) -> dict[str, Any]:
        """The feature in `datasets.Features.to_dict()` form (the data files' `huggingface` schema metadata)."""
        if self.dtype == "image":
            return {"_type": "Image"}
        value = {"dtype": self.dtype, "_type": "Value"}
        return value if self.shape == (1,) else {"feature": value, "length": self.shape[0], "_type": "List"}


def index_features() -> dict[str, Feature]:
    return {"timestamp": Feature("float32", (1,)), "frame_index": Feature("int64", (1,)),
            "episode_index": Feature("int64", (1,)), "index": Feature("int64", (1,)),
            "task_index": Feature("int64", (1,))}


class LowDimStats:
    """Exact min/max/mean/std/count of [N, D] rows, streaming; quantiles from a bounded uniform reservoir."""

    def __init__(self, width: int, seed: int = 0) -> None:
        self.count = 0
        self.min = np.full(width, np.inf)
        self.max = np.full(width, -np.inf)
        self.mean = np.zeros(width)
        self.m2 = np.zeros(width)
        self.reservoir = np.empty((0, width))
        self.rng = np.random.default_rng(seed)

    def update(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=np.float64).reshape(len(rows), -1)
        n = len(rows)
        if n == 0:
            return
        self.min = np.minimum(self.min, rows.min(0))
        self.max = np.maximum(self.max, rows.max(0))
        mean, m2 = rows.mean(0), ((rows - rows.mean(0)) ** 2).sum(0)
        total = self.count + n
        delta = mean - self.mean
        self.mean = self.mean + delta * n / total
        self.m2 = self.m2 + m2 + delta**2 * self.count * n / total
        self._sample(rows)
        self.count = total

    def _sample(self, rows: np.ndarray) -> None:
        taken = min(RESERVOIR_ROWS - len(self.reservoir), len(rows))
        if taken > 0:
            self.reservoir = np.concatenate([self.reservoir, rows[:taken]])
            rows = rows[taken:]
        if len(rows) == 0:
            return
        # Algorithm R: the t-th row (0-based) replaces a uniform slot with probability RESERVOIR_ROWS / (t + 1)
        t = self.count + max(taken, 0) + np.arange(len(rows))
        slot = self.rng.integers(0, t + 1)
        keep = slot < RESERVOIR_ROWS
        self.reservoir[slot[keep]] = rows[keep]

    def result(self) -> dict[str, list]:
        std = np.sqrt(self.m2 / max(self.count, 1))
        out = {"min": self.min, "max": self.max, "mean": self.mean, "std": std}
        for q, value in zip(QUANTILES, np.quantile(self.reservoir, QUANTILES, axis=0), strict=True):
            out[quantile_key(q)] = value
        stats = {k: v.tolist() for k, v in out.items()}
        stats["count"] = [int(self.count)]
        return stats


class ImageStats:
    """Per-channel statistics of uint8 [N, H, W, C] frames scaled to [0, 1], as LeRobot's (shape [C, 1, 1]);
    exact, quantiles included, from a histogram of the 256 levels of each channel."""

    def __init__(self, channels: int) -> None:
        self.hist = np.zeros((channels, 256), dtype=np.int64)
        self.frames = 0

    def update(self, frames: np.ndarray) -> None:
        self.frames += len(frames)
        for c in range(self.hist.shape[0]):
            self.hist[c] += np.bincount(frames[..., c].ravel(), minlength=256)

    def result(self) -> dict[str, list]:
        levels = np.arange(256) / 255.0
        total = self.hist.sum(1)
        present = self.hist > 0
        mean = (self.hist * levels).sum(1) / total
        std = np.sqrt((self.hist * (levels[None] - mean[:, None]) ** 2).sum(1) / total)
        cum = np.cumsum(self.hist, 1)
        out = {
            "min": [levels[np.argmax(p)] for p in present],
            "max": [levels[255 - np.argmax(p[::-1])] for p in present],
            "mean": mean, "std": std,
        }
        for q in QUANTILES:
            out[quantile_key(q)] = [levels[np.searchsorted(c, q * t)] for c, t in zip(cum, total, strict=True)]
        stats = {k: [[[float(x)]] for x in v] for k, v in out.items()}
        stats["count"] = [int(self.frames)]
        return stats


def episode_stat_columns(name: str, feature: Feature, arr: np.ndarray) -> dict[str, list]:
    """One episode's statistics of a feature as LeRobot's writer adds them to meta/episodes
    (`save_episode`: `flatten_dict({"stats": episode_stats})`): a `stats/<feature>/<stat>` column per statistic,
    of the same shapes as stats.json's; `dataset_tools.delete_episodes` and `aggregate_stats` rebuild stats.json
    from them."""
    stats = _new_stats(feature)
    stats.update(arr)
    return {f"stats/{name}/{k}": v for k, v in stats.result().items()}


def _new_stats(feature: Feature) -> LowDimStats | ImageStats:
    return ImageStats(feature.shape[-1]) if feature.is_frames else LowDimStats(int(np.prod(feature.shape)))


def quantile_key(q: float) -> str:
    return f"q{round(q * 100):02d}"


def encode_png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


class LeRobotWriter:
    """Writes a LeRobot v3.0 dataset into `root` (a fresh folder), one episode at a time.

    `add_episode` takes one episode's feature columns (numpy, [N, ...]; image and video features uint8
    [N, H, W, C]) and its extra episode-metadata columns; `close` writes the metadata. Holds one episode, the
    statistics and, per video feature, one open video file.
    """

    def __init__(self, root: Path, features: dict[str, Feature], *, fps: int, robot_type: str | None,
                 tasks: Sequence[str], data_file_size_in_mb: int = DATA_FILE_SIZE_IN_MB,
                 video_file_size_in_mb: int = VIDEO_FILE_SIZE_IN_MB) -> None:
        bad = [k for k in features if "/" in k or k in INDEX_FEATURES]
        if bad:
            raise ValueError(f"feature name {bad[0]!r} is reserved or holds '/'")
        self.root = Path(root)
        self.features = {**features, **index_features()}
        self.fps, self.robot_type, self.tasks = fps, robot_type, list(tasks)
        self.max_bytes = data_file_size_in_mb * 2**20
        self.video_mb = video_file_size_in_mb
        # video features live in videos/, not in the data files (LeRobot's `get_hf_features_from_features`)
        in_data = {k: f for k, f in self.features.items() if f.dtype != "video"}
        hf = {"info": {"features": {k: f.hf_dict() for k, f in in_data.items()}}}
        self.schema = pa.schema([(k, f.arrow_type) for k, f in in_data.items()],
                                metadata={"huggingface": json.dumps(hf)})
        self.stats: dict[str, LowDimStats | ImageStats] = {k: _new_stats(f) for k, f in self.features.items()}
        self.videos = {k: lerobot_video.VideoWriter(self.root, k, fps=fps, max_bytes=video_file_size_in_mb * 2**20,
                                                    chunks_size=CHUNKS_SIZE)
                       for k, f in self.features.items() if f.dtype == "video"}
        self.video_info: dict[str, dict[str, Any]] = {}
        self.episodes: list[dict[str, Any]] = []
        self.frames = 0
        self.chunk = self.file = 0
        self.writer: pq.ParquetWriter | None = None
        self.file_bytes = 0

    def add_episode(self, columns: dict[str, np.ndarray], task_index: int, extra: dict[str, Any]) -> None:
        n = len(next(iter(columns.values())))
        if self.writer is not None and self.file_bytes >= self.max_bytes:
            self._next_file()
        ep = len(self.episodes)
        values = dict(columns)
        values["timestamp"] = (np.arange(n) / self.fps).astype(np.float32)
        values["frame_index"] = np.arange(n, dtype=np.int64)
        values["episode_index"] = np.full(n, ep, dtype=np.int64)
        values["index"] = np.arange(self.frames, self.frames + n, dtype=np.int64)
        values["task_index"] = np.full(n, task_index, dtype=np.int64)
        arrays = []
        episode_stats: dict[str, Any] = {}
        video_columns: dict[str, Any] = {}
        for name, feature in self.features.items():
            arr = values[name] if feature.is_frames else np.asarray(values[name], np.dtype(feature.dtype))
            self.stats[name].update(arr)  # of the values as written (video: as given to the encoder)
            episode_stats.update(episode_stat_columns(name, feature, arr))
            if feature.dtype == "video":
                video_columns.update(self.videos[name].add_episode(arr))
            else:
                arrays.append(self._to_arrow(arr, feature))
        table = pa.Table.from_arrays(arrays, schema=self.schema)
        if self.writer is None:
            path = self.root / DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(path, self.schema)
        self.writer.write_table(table)
        self.file_bytes += table.nbytes
        self.episodes.append({
            "episode_index": ep, "tasks": [self.tasks[task_index]], "length": n,
            "data/chunk_index": self.chunk, "data/file_index": self.file,
            "dataset_from_index": self.frames, "dataset_to_index": self.frames + n,
            **video_columns, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, **extra,
            **episode_stats,
        })
        self.frames += n

    @staticmethod
    def _to_arrow(arr: np.ndarray, feature: Feature) -> pa.Array:
        if feature.dtype == "image":
            return pa.array([{"bytes": encode_png(f), "path": None} for f in arr], type=IMAGE_TYPE)
        arr = np.ascontiguousarray(arr, dtype=np.dtype(feature.dtype))
        if feature.shape == (1,):
            return pa.array(arr.reshape(-1))
        return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), type=feature.arrow_type)

    def _next_file(self) -> None:
        self.writer.close()
        self.writer, self.file_bytes = None, 0
        self.file += 1
        if self.file == CHUNKS_SIZE:
            self.chunk, self.file = self.chunk + 1, 0

    def abort(self) -> None:
        """Close the open files without writing meta/ (the caller removes the folder)."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        for video in self.videos.values():
            video.abort()

    def close(self) -> dict[str, Any]:
        """Write meta/: episodes, tasks, stats and info. Returns info."""
        if self.writer is not None:
            self.writer.close()
        for key, video in self.videos.items():
            info = video.close()
            if info is not None:
                self.video_info[key] = info
        meta = self.root / "meta"
        (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), self.root / EPISODES_PATH)
        _write_tasks(self.tasks, self.root / TASKS_PATH)
        stats = {k: s.result() for k, s in self.stats.items()}
        (self.root / STATS_PATH).write_text(json.dumps(stats, indent=1) + "\n")
        info = self.info()
        (self.root / INFO_PATH).write_text(json.dumps(info, indent=4) + "\n")
        return info

    def info(self) -> dict[str, Any]:
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": self.max_bytes // 2**20,
            "video_files_size_in_mb": self.video_mb,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": DATA_PATH,
            "video_path": lerobot_video.VIDEO_PATH if self.videos else None,
            "features": {k: self._feature_dict(k, f) for k, f in self.features.items()},
        }

    def _feature_dict(self, key: str, feature: Feature) -> dict[str, Any]:
        out = feature.to_dict()
        if feature.dtype == "video" and key in self.video_info:
            out["info"] = self.video_info[key]  # as LeRobot's `update_video_info` reads it from file 0
        return out


def _write_tasks(tasks: Sequence[str], path: Path) -> None:
    """meta/tasks.parquet as pandas writes a frame indexed by the task text with a `task_index` column."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(list(tasks))})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)
