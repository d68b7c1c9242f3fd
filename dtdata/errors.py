"""Errors dtdata raises. Each names the file, episode and field it is about, so the CLI prints one line."""

from __future__ import annotations

from pathlib import Path


class DtdataError(Exception):
    """Base error: `file: episode: field: message`, with the parts that are known."""

    def __init__(
        self,
        message: str,
        *,
        file: str | Path | None = None,
        episode: str | int | None = None,
        field: str | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.file = str(file) if file is not None else None
        self.episode = episode
        self.field = field

    def __str__(self) -> str:
        parts = [p for p in (self.file, self.episode, self.field) if p is not None and p != ""]
        return ": ".join([*map(str, parts), self.message])


class InputError(DtdataError):
    """An input file is unreadable, malformed or inconsistent."""


class StoreError(DtdataError):
    """A store is missing, malformed, or does not hold what was asked for."""


class SimulationError(DtdataError):
    """The simulator cannot build an environment or replay an episode."""


class ConfigError(DtdataError):
    """A configuration value is out of range or inconsistent."""


class OptionError(ConfigError, ValueError):
    """An option of the library's own configs (`learn/`: model, heads, trainer) is out of range. `field` names
    it as the config does (`batch_size`); the message says why and reads on its own. A ValueError too, for
    callers of `learn/` that catch those."""

    def __str__(self) -> str:
        return self.message


class EngineError(DtdataError):
    """Distributed or parallel work failed for a reason of its own (a lost worker, an unreachable cluster)."""


class TrainingError(DtdataError):
    """Training itself failed (the loss diverged)."""
