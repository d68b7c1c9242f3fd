"""Where a recording goes: an .rrd file, a spawned native viewer, or a web viewer served over HTTP.

`auto` spawns the viewer where one can show (DISPLAY or WAYLAND_DISPLAY set and the `rerun` binary found),
and otherwise saves to a file, saying so. Files are written beside their target and renamed into place when
complete. Every recording gets a fresh id and its blueprint is sent as the active one, so a viewer that
remembers an older layout for the application shows this one.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dtdata.errors import ConfigError
from dtdata.io.atomic import partial_path

APP_ID = "dtdata"
SINKS = ("auto", "save", "spawn", "serve")
GRPC_PORT = 9876


@dataclass(frozen=True)
class Target:
    sink: str  # save, spawn or serve
    where: str  # the file, or the URL to open
    note: str | None = None  # why `auto` chose what it chose


def display_available() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_binary() -> str | None:
    """The `rerun` viewer: on PATH, or beside the running Python (a venv's bin not on PATH)."""
    found = shutil.which("rerun")
    if found:
        return found
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None


def resolve(sink: str, save: Path | None, default_file: Path, port: int) -> Target:
    """The concrete sink for a request."""
    if sink not in SINKS:
        raise ConfigError(f"sink must be one of {', '.join(SINKS)}, got {sink!r}")
    if sink == "save" or (sink == "auto" and save is not None):
        return Target("save", str(save or default_file))
    if sink == "serve":
        return Target("serve", web_url(port))
    if sink == "spawn":
        if viewer_binary() is None:
            raise ConfigError("--spawn: no `rerun` viewer binary found (install rerun-sdk, or use --save)")
        return Target("spawn", f"rerun viewer on port {GRPC_PORT}")
    if display_available() and viewer_binary() is not None:
        return Target("spawn", f"rerun viewer on port {GRPC_PORT}")
    why = "no display (DISPLAY and WAYLAND_DISPLAY unset)" if not display_available() else "no `rerun` viewer binary"
    return Target("save", str(default_file), note=f"{why}: saving to {default_file}; open it with `rerun {default_file}`")


def web_url(port: int) -> str:
    return f"http://localhost:{port}/?url=rerun%2Bhttp://localhost:{GRPC_PORT}/proxy"


class Recording:
    """A rerun recording stream bound to one target; `close()` flushes and finishes it."""

    def __init__(self, target: Target, blueprint: Any, port: int) -> None:
        import rerun as rr

        self.target = target
        self.stream = rr.RecordingStream(APP_ID, recording_id=str(uuid.uuid4()))
        self._partial: Path | None = None
        if target.sink == "save":
            final = Path(target.where)
            final.parent.mkdir(parents=True, exist_ok=True)
            self._partial = partial_path(final)
            self.stream.save(self._partial)
        elif target.sink == "serve":
            self.stream.serve_web(open_browser=False, web_port=port, grpc_port=GRPC_PORT)
        else:
            _spawn(self.stream)
        self.stream.send_blueprint(blueprint, make_active=True, make_default=True)

    def close(self) -> None:
        """Flush; a saved file is renamed into place. A served recording stays up until the process ends."""
        self.stream.flush(blocking=True)
        if self.target.sink == "serve":
            return
        self.stream.disconnect()
        if self._partial is not None:
            os.replace(self._partial, self.target.where)

    def abort(self) -> None:
        if self._partial is not None:
            self.stream.disconnect()
            self._partial.unlink(missing_ok=True)


def _spawn(stream: Any) -> None:
    """Start the native viewer and stream to it; a venv's bin folder is put on PATH for it if needed."""
    binary = viewer_binary()
    if binary is None:
        raise ConfigError("no `rerun` viewer binary found (install rerun-sdk, or use --save)")
    folder = str(Path(binary).parent)
    path = os.environ.get("PATH", "")
    if folder not in path.split(os.pathsep):
        os.environ["PATH"] = os.pathsep.join([folder, path]) if path else folder
    stream.spawn(port=GRPC_PORT, connect=True)


def serve_until_interrupted(poll_s: float = 1.0) -> None:
    """Keep a served recording up until Ctrl-C."""
    try:
        while True:
            time.sleep(poll_s)
    except KeyboardInterrupt:
        return
