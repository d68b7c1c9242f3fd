"""robosuite's start-up and per-reset noise is quiet in any process that imports dtdata.sim; real warnings show."""

from __future__ import annotations

import subprocess
import sys

from dtdata.sim.logs import NOISE

SCRIPT = """
import logging
logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
import dtdata.sim
from dtdata.sim import env as E
env = E.make_env(E.default_env_args("lift", reward_shaping=False))
env.reset()
from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER
ROBOSUITE_DEFAULT_LOGGER.warning("a real robosuite warning")
ROBOSUITE_DEFAULT_LOGGER.info("an info record")
"""


def test_robosuite_noise_is_dropped_and_real_warnings_show_once():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300,
                         env={"OMP_NUM_THREADS": "1", **__import__("os").environ})
    assert out.returncode == 0, out.stderr
    text = out.stdout + out.stderr
    assert [n for n in NOISE if n in text] == []
    assert text.count("a real robosuite warning") == 1
    assert "an info record" not in text
