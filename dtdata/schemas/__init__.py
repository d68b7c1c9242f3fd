"""Column names, path templates, Arrow types and the manifest model of a dtdata store. Imports nothing of ours."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

FORMAT_NAME = "dtdata"
FORMAT_VERSION = 2  # 2: heavy columns (camera frames) in frames parts beside the steps parts
MANIFEST = "dtdata.json"
EPISODES_FILE = "episodes.parquet"
MODELS_FILE = "models.parquet"
STEPS_DIR = "steps"
FRAMES_DIR = "frames"
SOURCES = ("ph", "mh", "mg")  # the dataset tiers, best first
EVAL_SOURCE = "eval"  # the source of a run's recorded rollouts (`dtdata evaluate`)

# steps columns
EPISODE = "episode"
STEP = "step"
ACTION = "action"
STATE = "state"
REWARD = "reward"
DONE = "done"
SUCCESS = "success"
REWARD_PREFIX = "reward."

# robomimic dataset path <-> steps column, for the renamed ones; everything else maps "/" -> "."
_DATASET_TO_COLUMN = {"actions": ACTION, "states": STATE, "rewards": REWARD, "dones": DONE}
STEP_KEY_COLUMNS = (EPISODE, STEP)


def column_for_dataset(path: str) -> str:
    return _DATASET_TO_COLUMN.get(path, path.replace("/", "."))


def reward_column(name: str) -> str:
    """`semi-sparse` -> `reward.semi_sparse`."""
    return REWARD_PREFIX + name.replace("-", "_")


def steps_reward_column(reward: str) -> str:
    """The steps column a reward's return sums: `reward` as recorded, else `reward.<name>`."""
    return REWARD if reward == RECORDED else reward_column(reward)

def return_column(name: str) -> str:
    return RETURN_PREFIX + name.replace("-", "_")


def percentile_column(name: str) -> str:
    return PERCENTILE_PREFIX + name.replace("-", "_")


def discounted_column(name: str) -> str:
    """`semi-sparse` -> `discounted.semi_sparse`: the discounted return-to-go G_t (`dtdata returns`)."""
    return "discounted." + name.replace("-", "_")


def nstep_column(name: str) -> str:
    """The n-step return R^(n)_t of a reward."""
    return "nstep." + name.replace("-", "_")


def bootstrap_column(name: str) -> str:
    """The step t+n an n-step return bootstraps from (-1 where the episode ends first)."""
    return "nstep_bootstrap." + name.replace("-", "_")


def discount_column(name: str) -> str:
    """The discount of the bootstrap, γ^n (0 where the episode ends first)."""
    return "nstep_discount." + name.replace("-", "_")


def returns_fields(name: str) -> list[pa.Field]:
    """The steps columns `dtdata returns` writes for one reward, with their types."""
    return [pa.field(discounted_column(name), pa.float64()), pa.field(nstep_column(name), pa.float64()),
            pa.field(bootstrap_column(name), pa.int32()), pa.field(discount_column(name), pa.float64())]


RETURN_PREFIX = "return."
PERCENTILE_PREFIX = "percentile."
SCORE_PREFIX = "quality."  # per-episode quality scores (dtdata.quality.scores)
FIDELITY_PREFIX = "fidelity."  # per-episode replay-vs-recording checks (relabel), `fidelity.<check>`
SUCCESS_STEP = "success_step"  # episodes column: the first step of success (quality)


def steps_part_path(task: str, source: str, part: int) -> str:
    """Relative path of one steps part file."""
    return f"{task}/{STEPS_DIR}/source={source}/part-{part:05d}.parquet"


def frames_part_path(steps_part: str) -> str:
    """The frames part beside a steps part: the same name under `<task>/frames/` instead of `<task>/steps/`."""
    task, rest = steps_part.split(f"/{STEPS_DIR}/", 1)
    return f"{task}/{FRAMES_DIR}/{rest}"


#: a row group holds whole episodes and, unless one episode alone is larger, at most this many bytes (in memory)
ROW_GROUP_BYTES = 128 * 2**20
#: ... and, as written by convert, about this many rows at most: Lift's light columns take ~1.3 KB a step, so a
#: group is ~21 MB, written behind the read while the next episodes are gathered (a 64k-row group was one
#: write at the end, and convert's memory grew with the file up to it)
ROW_GROUP_ROWS = 16_384
#: a steps column wider than this (bytes per step), or any image-shaped one, is heavy: it lives in the frames part
HEAVY_COLUMN_BYTES = 1024


def is_heavy(dtype: str | np.dtype, shape: tuple[int, ...]) -> bool:
    """Camera frames (H, W[, C]) and any other column wider than HEAVY_COLUMN_BYTES per step."""
    return len(shape) >= 2 or int(np.prod(shape or (1,))) * np.dtype(dtype).itemsize > HEAVY_COLUMN_BYTES


def arrow_type_for(dtype: np.dtype, width: int | None) -> pa.DataType:
    """Arrow type of a steps column: a scalar per step, or a fixed-size list of `width` values."""
    base = pa.from_numpy_dtype(np.dtype(dtype))
    return base if width is None else pa.list_(base, width)


EPISODES_BASE_SCHEMA = pa.schema(
    [
        ("episode", pa.int64()),
        ("task", pa.string()),
        ("source", pa.string()),
        ("demo", pa.string()),
        ("demo_index", pa.int64()),
        ("source_file", pa.string()),
        ("length", pa.int64()),
        ("filter_keys", pa.list_(pa.string())),
        ("model_sha256", pa.string()),
        ("ep_meta", pa.string()),
        ("h5_attrs", pa.string()),  # every demo attribute but model_file, losslessly encoded (JSON)
    ]
)

MODELS_SCHEMA = pa.schema([("model_sha256", pa.string()), ("model_xml", pa.string())])


@dataclass(frozen=True)
class ColumnSpec:
    """How one robomimic dataset of a demo is held in the steps table."""

    column: str
    dataset: str  # path relative to the demo group
    dtype: str  # numpy dtype string, as recorded
    shape: tuple[int, ...]  # per-step shape, () for scalars

    @property
    def width(self) -> int | None:
        return int(np.prod(self.shape)) if self.shape else None

    @property
    def arrow_type(self) -> pa.DataType:
        return arrow_type_for(np.dtype(self.dtype), self.width)

    def to_dict(self) -> dict:
        return {"column": self.column, "dataset": self.dataset, "dtype": self.dtype, "shape": list(self.shape)}

    @classmethod
    def from_dict(cls, d: dict) -> ColumnSpec:
        return cls(d["column"], d["dataset"], d["dtype"], tuple(d["shape"]))


#: store task name -> robosuite env_name (robomimic's tasks)
TASKS = {
    "lift": "Lift",
    "can": "PickPlaceCan",
    "square": "NutAssemblySquare",
    "transport": "TwoArmTransport",
    "tool_hang": "ToolHang",
}


def task_of(env_name: str) -> str:
    """The store's task folder for a robosuite env name; unknown envs get their lower-cased name."""
    for task, name in TASKS.items():
        if name == env_name:
            return task
    return env_name.lower()


# --- domain constants ----------------------------------------------------------------------------------

#: robomimic's low-dim observation for the single-arm tasks (its bc_rnn low_dim configs)
#: the reward every command ranks, trains and exports by unless told (the seed project's semi-sparse one)
DEFAULT_REWARD = "semi-sparse"
#: the recorded reward column, named as a reward (`dtdata quality --reward recorded`)
RECORDED = "recorded"

DEFAULT_OBS_KEYS = ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")
#: robomimic's rollout horizons per source (its Lift and Can configs); unknown sources get the longest
SOURCE_HORIZONS = {"ph": 400, "mh": 500, "mg": 400}
DEFAULT_HORIZON = max(SOURCE_HORIZONS.values())
#: a source's tier: ph (proficient humans) above mh (multi-human) above mg (machine-generated); others 0
TIER = {src: len(SOURCES) - i for i, src in enumerate(SOURCES)}


def horizon_for(sources: list[str]) -> int:
    """The evaluation horizon of a run: the longest of its training sources' horizons."""
    return max((SOURCE_HORIZONS.get(s, DEFAULT_HORIZON) for s in sources), default=DEFAULT_HORIZON)


def by_tier(sources) -> list[str]:
    """Sources best tier first (ph, mh, mg), then any others by name."""
    return sorted(sources, key=lambda s: (-TIER.get(s, 0), s))
