"""The simulator side of dtdata: robosuite environments built from robomimic env_args, state replay, and the
scripted policies that `dtdata generate` records. robosuite and MuJoCo are imported inside functions only.

Importing this package quiets robosuite's own start-up and per-reset log noise once per process (sim/logs.py).
robosuite's private attributes are reached only through named functions in sim/env.py."""

from dtdata.sim.logs import quiet_robosuite

quiet_robosuite()
