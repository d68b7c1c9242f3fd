"""Episode quality scores: the registry name -> definition, and the statistics that judge a score against a
known ordering of the episodes (robomimic's MH operator tiers, a column).

Every score is one number per episode, stored as `quality.<name>`, and higher is better: a score measures
something in its own unit (`measure`) and the column holds `sign · measure`, so a "lower is better" measure
(idle fraction, jerk, length) is stored negated. A per-episode score is a pure function of one episode's arrays;
the learned score needs the whole task and lives in dtdata.learn.loglik (torch is imported there alone).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from dtdata import schemas as S
from dtdata.errors import ConfigError

COLUMN_PREFIX = S.SCORE_PREFIX
# steps columns the scores read
EEF = "obs.robot0_eef_pos"
OBJECT = "obs.object"
DENSE = S.reward_column("dense")

#: an arm action component below this (robosuite's normalised [-1, 1] units) counts as no command
ACTION_EPS = 0.05
#: an end-effector displacement below this (metres per step) counts as no motion
MOTION_EPS = 1e-3
#: the object counts as grasped once it has risen this far (metres) above where it started
LIFT_EPS = 0.01
#: a gripper command within ±this of 0 holds the gripper as it is (no open/close reversal)
GRIP_EPS = 0.1
#: where the object's position sits in `obs.object`, per task: Lift's cube_pos leads; PickPlaceCan's object
#: observation starts with the can-to-gripper pose and holds Can_pos at 7..9. Other tasks: the first three.
OBJECT_POSITION = {"can": (7, 10)}


def object_position(task: str) -> slice:
    start, stop = OBJECT_POSITION.get(task, (0, 3))
    return slice(start, stop)


@dataclass(frozen=True)
class ScoredEpisode:
    """One episode's steps (t = 0..N-1) as a score reads them; a column the store lacks is None."""

    actions: np.ndarray  # [N, A], the gripper command last
    eef: np.ndarray | None = None  # [N, 3] end-effector position at s_t
    obj: np.ndarray | None = None  # [N, 3] the object's position at s_t
    success: np.ndarray | None = None  # [N] bool, success at s_{t+1}
    dense: np.ndarray | None = None  # [N] the relabelled dense reward

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


@dataclass(frozen=True)
class ScoreDef:
    name: str
    needs: tuple[str, ...]  # steps columns it reads (besides action)
    sign: float  # +1: a higher measure is better; -1: a lower one is; the column holds sign · measure
    unit: str
    help: str
    measure: Callable[[ScoredEpisode], float | None] | None = None  # per episode; None: undefined (ranks last)
    learned: bool = False  # needs the whole task (dtdata.learn.loglik), not one episode at a time

    @property
    def column(self) -> str:
        return score_column(self.name)

    @property
    def percentile(self) -> str:
        return score_percentile_column(self.name)

    def score(self, ep: ScoredEpisode) -> float | None:
        assert self.measure is not None, f"{self.name} is computed over a task"
        value = self.measure(ep)
        return None if value is None or math.isnan(value) else self.sign * float(value)


def score_column(name: str) -> str:
    """`path-efficiency` -> `quality.path_efficiency`."""
    return COLUMN_PREFIX + name.replace("-", "_")


def score_percentile_column(name: str) -> str:
    return "percentile." + score_column(name)


# --- the measures ---------------------------------------------------------------------------------------------


def length(ep: ScoredEpisode) -> float:
    """Steps N: the baseline every other score must beat (shorter demonstrations are better ones, often)."""
    return float(ep.length)


def return_rate(ep: ScoredEpisode) -> float:
    """Dense return per step: Σ_t dense_t / N."""
    assert ep.dense is not None
    return float(np.sum(ep.dense)) / max(ep.length, 1)


def time_to_success(ep: ScoredEpisode) -> float | None:
    """Steps to the first success, t* + 1; None (ranked below every success) if it never succeeds."""
    assert ep.success is not None
    hits = np.flatnonzero(ep.success)
    return float(hits[0] + 1) if hits.size else None


def idle_fraction(ep: ScoredEpisode) -> float:
    """Share of the N-1 transitions with every arm command below ACTION_EPS and the end effector moving less
    than MOTION_EPS; the gripper command is left out (holding it open or closed is no motion)."""
    assert ep.eef is not None
    if ep.length < 2:
        return 0.0
    quiet = np.max(np.abs(ep.actions[:-1, :-1]), axis=1) < ACTION_EPS
    still = np.linalg.norm(np.diff(ep.eef, axis=0), axis=1) < MOTION_EPS
    return float(np.mean(quiet & still))


def jerk(ep: ScoredEpisode) -> float:
    """Mean squared third difference of the arm commands, mean_t ‖a_{t+3} − 3a_{t+2} + 3a_{t+1} − a_t‖²."""
    arm = ep.actions[:, :-1]
    if ep.length < 4:
        return 0.0
    third = np.diff(arm, n=3, axis=0)
    return float(np.mean(np.sum(third**2, axis=1)))


def grasp_step(ep: ScoredEpisode) -> int | None:
    """The first t at which the object has risen LIFT_EPS above its start (it is held), None if never."""
    assert ep.obj is not None
    rise = ep.obj[:, 2] - ep.obj[0, 2]
    hits = np.flatnonzero(rise >= LIFT_EPS)
    return int(hits[0]) if hits.size else None


def path_efficiency(ep: ScoredEpisode) -> float:
    """Straight-line distance from the start to where the object was grasped over the end effector's path
    length to there, in [0, 1]; 0 if the object is never grasped, 1 for a grasp at the first step."""
    assert ep.eef is not None
    t_g = grasp_step(ep)
    if t_g is None:
        return 0.0
    path = float(np.sum(np.linalg.norm(np.diff(ep.eef[: t_g + 1], axis=0), axis=1)))
    straight = float(np.linalg.norm(ep.eef[t_g] - ep.eef[0]))
    return 1.0 if path <= 1e-12 else min(straight / path, 1.0)


def gripper_reversals(ep: ScoredEpisode) -> float:
    """Open/close reversals of the gripper command: sign changes of a_t[-1], a command within ±GRIP_EPS of 0
    holding the previous one."""
    g = ep.actions[:, -1]
    signs = np.sign(g[np.abs(g) > GRIP_EPS])
    return float(np.count_nonzero(np.diff(signs)))


#: the baseline a score must beat
BASELINE = "length"

SCORES: dict[str, ScoreDef] = {
    d.name: d for d in (
        ScoreDef("length", (), -1.0, "steps", "-N: shorter is better (the baseline)", length),
        ScoreDef("return-rate", (DENSE,), 1.0, "dense reward per step", "dense return / N (needs relabel)",
                 return_rate),
        ScoreDef("time-to-success", (S.SUCCESS,), -1.0, "steps",
                 "-(t*+1), steps to the first success; none without success (needs relabel)", time_to_success),
        ScoreDef("idle", (EEF,), -1.0, "share of steps", "-(share of steps with no arm command and no motion)",
                 idle_fraction),
        ScoreDef("jerk", (), -1.0, "action units² per step⁶", "-(mean squared third difference of the arm commands)",
                 jerk),
        ScoreDef("path-efficiency", (EEF, OBJECT), 1.0, "ratio in [0, 1]",
                 "straight line to the grasp / end-effector path to it", path_efficiency),
        ScoreDef("gripper-chatter", (), -1.0, "reversals", "-(open/close reversals of the gripper command)",
                 gripper_reversals),
        ScoreDef("bc-loglik", ("obs.*",), 1.0, "nats per step",
                 "mean action log-likelihood under a BC model trained on the other operators (or folds)",
                 learned=True),
    )
}


def get(name: str) -> ScoreDef:
    try:
        return SCORES[name]
    except KeyError:
        raise ConfigError(f"unknown score {name!r} (known: {', '.join(SCORES)})", field="--score") from None


def available(defn: ScoreDef, columns: Sequence[str]) -> str | None:
    """Why a score cannot be computed from steps with these columns (None: it can)."""
    missing = [c for c in defn.needs if c != "obs.*" and c not in columns]
    if defn.learned and not any(c.startswith("obs.") for c in columns):
        missing.append("obs.*")
    if not missing:
        return None
    hint = " (run `dtdata relabel` first)" if set(missing) & {DENSE, S.SUCCESS} else ""
    return f"score {defn.name!r} needs steps column {missing[0]!r}{hint}"


# --- judging a score against an ordering ------------------------------------------------------------------------


def fill_undefined(values: np.ndarray) -> np.ndarray:
    """Undefined scores (NaN) below every defined one, tied among themselves."""
    values = np.asarray(values, dtype=np.float64)
    bad = np.isnan(values)
    if bad.all():
        return np.zeros_like(values)
    out = values.copy()
    out[bad] = np.nanmin(values) - 1.0
    return out


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (ties share them), 1-based."""
    order = np.argsort(x, kind="mergesort")
    sorted_x = x[order]
    ranks = np.empty(len(x), dtype=np.float64)
    starts = np.flatnonzero(np.r_[True, sorted_x[1:] != sorted_x[:-1]])
    ends = np.r_[starts[1:], len(x)]
    for s, e in zip(starts, ends, strict=True):
        ranks[order[s:e]] = (s + e + 1) / 2.0
    return ranks


def spearman(score: np.ndarray, truth: np.ndarray) -> float | None:
    """Spearman ρ (Pearson correlation of average ranks); None if either side is constant or n < 2."""
    if len(score) < 2:
        return None
    a, b = _ranks(fill_undefined(score)), _ranks(np.asarray(truth, dtype=np.float64))
    a, b = a - a.mean(), b - b.mean()
    den = math.sqrt(float(np.sum(a * a)) * float(np.sum(b * b)))
    return None if den == 0 else float(np.sum(a * b) / den)


def concordance(score: np.ndarray, truth: np.ndarray, chunk: int = 2048) -> float | None:
    """AUROC generalised to ordered levels: over every pair of episodes at different levels of `truth`, the
    share in which the better one scores higher (ties count ½). Two levels: the AUROC. None without pairs."""
    s, t = fill_undefined(score), np.asarray(truth, dtype=np.float64)
    wins, pairs = 0.0, 0.0
    for i in range(0, len(s), chunk):
        ds = s[i:i + chunk, None] - s[None, :]
        dt = t[i:i + chunk, None] - t[None, :]
        better = dt > 0  # row episode ranks above column episode in truth
        wins += float(np.sum((ds > 0) & better) + 0.5 * np.sum((ds == 0) & better))
        pairs += float(np.sum(better))
    return None if pairs == 0 else wins / pairs


def ordering_levels(filter_keys: Sequence[Sequence[str]], sources: Sequence[str],
                    order: Sequence[str]) -> np.ndarray:
    """Per episode, len(order) − i for the first name of `order` (best first) it carries as a filter key or is
    the source of; NaN for episodes in none."""
    out = np.full(len(sources), np.nan)
    for j, (keys, source) in enumerate(zip(filter_keys, sources, strict=True)):
        have = set(keys or ()) | {source}
        for i, name in enumerate(order):
            if name in have:
                out[j] = len(order) - i
                break
    return out


@dataclass(frozen=True)
class Judged:
    score: str
    episodes: int  # in the ordering
    rho: float | None
    auroc: float | None
    beats_baseline: bool | None  # both ρ and AUROC above the length baseline's (None for the baseline itself)


def judge(scores: Mapping[str, np.ndarray], truth: np.ndarray) -> list[Judged]:
    """Each score's ρ and AUROC against `truth` (higher = better, NaN = not in the ordering), the baseline
    first; a score beats the baseline when both its ρ and its AUROC are higher."""
    keep = ~np.isnan(truth)
    rows = {name: (spearman(v[keep], truth[keep]), concordance(v[keep], truth[keep])) for name, v in scores.items()}
    base = rows.get(BASELINE)
    out = []
    for name in sorted(rows, key=lambda n: (n != BASELINE, list(SCORES).index(n) if n in SCORES else 99)):
        rho, auc = rows[name]
        beats = None
        if name != BASELINE and base is not None and None not in (rho, auc, *base):
            beats = bool(rho > base[0] and auc > base[1])  # type: ignore[operator]
        out.append(Judged(name, int(keep.sum()), rho, auc, beats))
    return out


_OPERATOR = re.compile(r"(better|okay|worse)_operator_\d+")


def operator_of(filter_keys: Sequence[str] | None) -> str | None:
    """The MH operator filter key an episode carries (robomimic's better_operator_1, ...), if any."""
    for key in filter_keys or ():
        if _OPERATOR.fullmatch(key):
            return key
    return None
