"""dtdata: robomimic demonstrations as a Parquet store, relabelled, ranked, trained on and inspected."""

import os as _os

__version__ = "0.1.0"

# OpenMP worker threads (torch's and MKL's) that run out of work spin before they sleep, 300,000 times by
# libgomp's default. Beside other busy processes that spinning starves the thread everyone waits for: 15
# training steps of naive BC took 29.6 s with torch's 2 threads on 2 busy cores, and 2.2 s with a spin of 1000
# (on a quiet machine 300 DT-3 steps took 10.8-11.6 s either way). Set before torch is imported; a
# GOMP_SPINCOUNT or OMP_WAIT_POLICY of the user's wins.
if "GOMP_SPINCOUNT" not in _os.environ and "OMP_WAIT_POLICY" not in _os.environ:
    _os.environ["GOMP_SPINCOUNT"] = "1000"
