"""robosuite's own log output, made quiet once per process (before robosuite is first imported).

robosuite logs through one logger, `robosuite_logs`, with a console handler of its own. Importing it warns
about a missing private macro file, robosuite_models and the mink IK controller (none of which dtdata uses),
every controller-config load is logged at INFO (robosuite's INFO and DEBUG records are dropped), and every reset of a Panda warns that it has no torso, head,
base or legs for the BASIC composite controller. Those records are dropped by a filter on that logger; any
other warning still shows, once, through robosuite's handler (not again through the root logger's).
`dtdata.sim` installs this on import, so every process that builds an env (workers included) has it.
"""

from __future__ import annotations

import logging

ROBOSUITE_LOGGER = "robosuite_logs"

#: substrings of robosuite's messages that say nothing about dtdata's work
NOISE = (
    "No private macro file found",
    "It is recommended to use a private macro file",
    "To setup, run: python",
    "Could not import robosuite_models",
    "Could not load the mink-based whole-body IK",
    "Loading controller configuration from",
    "but the robot does not have this component",
)


class DropRobosuiteNoise(logging.Filter):
    """Keeps robosuite's warnings and errors, but not the ones in NOISE; drops its INFO and DEBUG records."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return False
        message = record.getMessage()
        return not any(n in message for n in NOISE)


def quiet_robosuite() -> None:
    """Install the filter on robosuite's logger (idempotent; works before and after robosuite is imported)."""
    logger = logging.getLogger(ROBOSUITE_LOGGER)
    if not any(isinstance(f, DropRobosuiteNoise) for f in logger.filters):
        logger.addFilter(DropRobosuiteNoise())
    logger.propagate = False
