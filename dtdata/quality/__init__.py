"""How good each episode is: the per-episode figures %BC ranks by and the checks that say whether they rank well.

- `episodes`: returns, success, percentiles, %BC selections (`--top`, `--by`), the `--where` language and the rank
  statistics of a reward against success, speed and tier. Pure functions over polars frames.
- `scores`: the quality-score registry (`SCORES`, name -> definition; `dtdata quality --score`'s choices), each a
  pure function of one episode's arrays, and the statistics that judge a score against a known ordering.
- `store`: the same figures read from and written to a store's episode columns, with the parameters they were
  computed with, so a later command knows whether they are current; `--against`, the operator check.

The verb (`dtdata quality`) is dtdata.pipelines.quality; the learned score's model is in dtdata.learn.loglik.
"""
