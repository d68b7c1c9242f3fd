"""The Python API for one's own trainers: open a store, pick episodes, read just the steps columns needed.

    ds = open_store("store")
    sel = ds.select(where='source == "mh" and success', mask="better")
    arrays = sel.steps(["obs.object", "action", "reward.semi_sparse"])   # {"action": (N, 7), ...}
    for i, ep in enumerate(sel.episode_ids):                             # rows offsets[i]:offsets[i + 1]
        ...

Opening reads the manifest only; `episodes` reads one task's episodes table; `Selection.steps` reads only the
named columns of only the selected episodes (the episode filter is pushed into pyarrow's dataset scan).
Nothing here writes to the store: `dtdata quality` and `dtdata select` do.

For other learners: `Selection.transitions` gives n-step transitions (after `dtdata returns`), and
`mix_windows` / `mix_transitions` draw batches from several selections at fixed ratios, optionally prioritised:

    demos = ds.select(sources="ph")
    rollouts = open_store("run/rollouts").select(mask="success")
    sampler = mix_transitions([MixPart("demos", demos, 0.75), MixPart("rollouts", rollouts, 0.25)],
                              priority="percentile.semi_sparse", alpha=0.6, beta=0.4)
    batch = sampler.sample(64)   # .batch (obs, action, ret, next_obs, discount), .source, .index, .weights
"""
from __future__ import annotations

from dtdata.dataset import Dataset, Selection, open_store
from dtdata.pipelines.train.mixing_data import MixPart, mix_transitions, mix_windows

__all__ = ["Dataset", "MixPart", "Selection", "mix_transitions", "mix_windows", "open_store"]
