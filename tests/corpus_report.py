"""Measure dtdata against robomimic's own output on a corpus (tests/corpus.py), as a markdown table.

    python -m tests.corpus OUT && python -m tests.corpus_report OUT

Per file kind: export bit-exact; the largest reward difference on non-final steps and on the final step
(sparse files: relabelled sparse vs robomimic's rewards; --shaped: dense); done disagreements on non-final
steps; relabel's largest observation error per compared key, and the observation semantics fidelity finds
(where it records one) with robomimic's single-pass lag; and over every low-dim obs key, the largest error of
a replay in each semantics (quaternions compared as stored: q and -q differ here).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np


def _rewards(path: Path, name: str = "rewards") -> dict[str, np.ndarray]:
    import h5py

    with h5py.File(path, "r") as f:
        return {d: f["data"][d][name][()] for d in f["data"]}


def _column(store: Path, task: str, column: str) -> dict[str, np.ndarray]:
    from dtdata.io.store import Store

    s = Store.open(store)
    demo_of = {r["episode"]: r["demo"] for r in s.episodes(task, ["episode", "demo"]).to_dicts()}
    table = s.read_steps(task, [column]).sort_by([("episode", "ascending"), ("step", "ascending")])
    ep = table.column("episode").to_numpy()
    values = np.asarray(table.column(column).to_numpy(zero_copy_only=False), dtype=np.float64)
    return {demo_of[e]: values[ep == e] for e in np.unique(ep)}


def obs_errors(path: Path) -> dict[str, float]:
    """Largest |replayed - recorded| over every low-dim obs key of every demo, replayed in each semantics
    (sim.env OBS_MODES) from freshly loaded models, as dataset_states_to_obs.py reads them."""
    import h5py

    from dtdata.io.robomimic import RobomimicReader
    from dtdata.sim import env as E

    with RobomimicReader(path) as reader:
        env = E.make_env(reader.meta.env_args)
    worst: dict[str, float] = {}
    with h5py.File(path, "r") as f:
        for demo in f["data"].values():
            keys = [k for k in demo["obs"] if not k.endswith("_image")]
            for mode in E.OBS_MODES:
                E.restore_model(env, demo.attrs["model_file"])
                E.prime_observations(env)
                for t, state in enumerate(demo["states"][()]):
                    E.set_state(env, state)
                    now = E.observe(env, mode)
                    err = max(float(np.abs(now[k] - demo["obs"][k][t]).max()) for k in keys)
                    worst[mode] = max(worst.get(mode, 0.0), err)
    return worst


def measure(task: str, kind: str, path: Path, reference: dict[str, Path], work: Path) -> dict[str, str]:
    from dtdata import schemas as S
    from dtdata.io.store import Store
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert
    from dtdata.pipelines.export import ExportConfig
    from dtdata.pipelines.export import run as export
    from dtdata.pipelines.relabel import RelabelConfig
    from dtdata.pipelines.relabel import run as relabel
    from tests.h5compare import differences

    store = work / f"{task}_{kind}"
    convert(ConvertConfig((path,), store, source="ph"))
    export(ExportConfig(store, out=work / f"{task}_{kind}_back.hdf5"))
    exact = not differences(path, work / f"{task}_{kind}_back.hdf5")
    summary = relabel(RelabelConfig(store)).tasks[0]
    episodes = Store.open(store).episodes(task)
    modes = sorted(set(episodes["fidelity.obs_mode"].to_list())) if "fidelity.obs_mode" in episodes.columns else []
    lag = float(episodes["fidelity.obs_lag"].max()) if "fidelity.obs_lag" in episodes.columns else None
    row = {"obs mode": ",".join(modes) + (f" (lag {lag:.2g})" if lag else ""),"task": task, "kind": kind, "export": "bit-exact" if exact else "DIFFERS",
           "obs err": " ".join(f"{k} {v:.1e}" for k, v in summary.max_obs_err.items()) or "-"}
    for reward, ref_kind in (("sparse", "ld_d2"), ("dense", "ld_d2_shaped")):
        ref = path if kind != "raw" else reference[ref_kind]
        if kind != "raw" and ("shaped" in kind) != (reward == "dense"):
            continue
        theirs, ours = _rewards(ref), _column(store, task, S.reward_column(reward))
        mid = max(float(np.abs(ours[d][:-1] - theirs[d][:-1]).max()) for d in theirs)
        last = max(float(abs(ours[d][-1] - theirs[d][-1])) for d in theirs)
        steps = sum(len(r) - 1 for r in theirs.values())
        row[reward] = f"{mid:.1e} ({steps} steps) / final {last:.1e}"
    if kind != "raw":
        row["all obs keys"] = " ".join(f"{m} {v:.1e}" for m, v in obs_errors(path).items())
    if kind not in ("raw",):
        dones, success = _rewards(path, "dones"), _column(store, task, S.SUCCESS)
        bad = sum(int(np.count_nonzero(dones[d][:-1].astype(bool) != success[d][:-1].astype(bool)))
                  for d in dones)
        row["dones"] = f"{bad} differ"
    return row


def main(out: Path) -> None:
    from tests.corpus import load

    corpus = load(out)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for task, kinds in corpus.items():
            for kind, path in kinds.items():
                rows.append(measure(task, kind, path, kinds, Path(tmp)))
    cols = ["task", "kind", "export", "sparse", "dense", "dones", "obs err", "obs mode", "all obs keys"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(r.get(c, "") for c in cols) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
