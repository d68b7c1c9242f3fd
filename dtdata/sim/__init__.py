"""The simulator side of dtdata: robosuite environments built from robomimic env_args, state replay, and the
scripted policies that `dtdata generate` records. robosuite and MuJoCo are imported inside functions only."""
