"""The one progress callback every pipeline takes: `progress(description, done, total[, note])`.

`description` names the work (a file, a stage), `done` of `total` units are finished, `note` (train only) is a
short status such as the current loss. The CLI draws it as a bar; library callers may pass None.
"""

from __future__ import annotations

from collections.abc import Callable

Progress = Callable[..., None]
