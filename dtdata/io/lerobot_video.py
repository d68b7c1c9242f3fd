"""LeRobot v3.0 video features: camera frames encoded as LeRobot 0.4.4 encodes them, many episodes to a file.

Each episode is encoded on its own, as LeRobot's `encode_video_frames` does (PyAV, `libsvtav1`, `yuv420p`,
g=2, crf=30, preset 12, the dataset's fps; so every episode starts on a key frame), into memory, and its packets
are then appended, unchanged and shifted in time, to the camera's current file
`videos/<key>/chunk-XXX/file-XXX.mp4` (as LeRobot's `concatenate_video_files` does, without re-reading the
file). A new file starts once the current one would pass `video_files_size_in_mb`. Each episode's place is the
`videos/<key>/{chunk_index, file_index, from_timestamp, to_timestamp}` columns of meta/episodes: the seconds
into its file where its first frame starts and its last frame ends.

PyAV (`av`) is the `video` extra and is imported only here, inside the functions that use it.
"""

from __future__ import annotations

import contextlib
import io
import os
from pathlib import Path
from typing import Any

import numpy as np

from dtdata.errors import ConfigError

VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
#: LeRobot 0.4.4's defaults (`encode_video_frames`, `_get_codec_options`)
CODEC = "libsvtav1"
PIX_FMT = "yuv420p"
GOP = 2
CRF = 30
PRESET = 12
MISSING_AV = "--video needs the video extra (PyAV): pip install 'dtdata[video]'"


def require_av() -> Any:
    """The av module, or a ConfigError naming the extra to install."""
    try:
        import av
    except ImportError:
        raise ConfigError(MISSING_AV) from None
    return av


def encode_episode(frames: np.ndarray, fps: int) -> io.BytesIO:
    """One episode's uint8 [N, H, W, 3] frames as an mp4 in memory, encoded with LeRobot's settings."""
    av = require_av()
    # SVT-AV1 prints a banner of its configuration to stderr for every encoder it opens; errors only
    os.environ.setdefault("SVT_LOG", "1")
    buf = io.BytesIO()
    options = {"g": str(GOP), "crf": str(CRF), "preset": str(PRESET)}
    with av.open(buf, "w", format="mp4") as out:
        stream = out.add_stream(CODEC, fps, options=options)
        stream.pix_fmt = PIX_FMT
        stream.height, stream.width = frames.shape[1:3]
        for frame in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")))
        out.mux(stream.encode())
    buf.seek(0)
    return buf


def video_info(path: Path) -> dict[str, Any]:
    """info.json's `info` of a video feature, read from one of its files as LeRobot's `get_video_info` reads it."""
    av = require_av()
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        has_audio = bool(container.streams.audio)
        return {"video.height": stream.height, "video.width": stream.width,
                "video.codec": stream.codec.canonical_name, "video.pix_fmt": stream.pix_fmt,
                "video.is_depth_map": False, "video.fps": int(stream.base_rate), "video.channels": 3,
                "has_audio": has_audio}


class VideoWriter:
    """The files of one video feature, an episode at a time; holds one open file and one episode's packets."""

    def __init__(self, root: Path, key: str, *, fps: int, max_bytes: int, chunks_size: int) -> None:
        self.root, self.key, self.fps = Path(root), key, fps
        self.max_bytes, self.chunks_size = max_bytes, chunks_size
        self.chunk = self.file = 0
        self.out: Any = None  # the open output container
        self.stream: Any = None
        self.offset = 0  # the current file's duration so far, in its stream's time base
        self.file_bytes = 0
        self.episodes = 0

    def path(self, chunk: int, file: int) -> Path:
        return self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=chunk, file_index=file)

    def add_episode(self, frames: np.ndarray) -> dict[str, Any]:
        """Encode and append one episode's frames; returns its four `videos/<key>/...` episode columns."""
        av = require_av()
        buf = encode_episode(frames, self.fps)
        size = buf.getbuffer().nbytes
        # LeRobot's `_save_episode_video`: the first episode opens file 0; a later one starts a new file when
        # the current one and it would reach the limit together
        if self.out is not None and self.file_bytes + size >= self.max_bytes:
            self._close_file()
            self.file += 1
            if self.file == self.chunks_size:
                self.chunk, self.file = self.chunk + 1, 0
        with av.open(buf, "r", format="mp4") as src:
            ist = src.streams.video[0]
            if self.out is None:
                path = self.path(self.chunk, self.file)
                path.parent.mkdir(parents=True, exist_ok=True)
                self.out = av.open(str(path), "w", options={"movflags": "faststart"})
                self.stream = self.out.add_stream_from_template(ist, opaque=True)
                self.stream.time_base = ist.time_base
            if ist.time_base != self.stream.time_base:  # same fps, same muxer: never; shifts below assume it
                raise ValueError(f"{self.key}: episode time base {ist.time_base} != {self.stream.time_base}")
            for packet in src.demux(ist):
                if packet.dts is None:  # the demuxer's flush packet
                    continue
                packet.pts += self.offset
                packet.dts += self.offset
                packet.stream = self.stream
                self.out.mux(packet)
            tb, start, duration = ist.time_base, self.offset, ist.duration
        self.offset += duration
        self.file_bytes += size
        self.episodes += 1
        prefix = f"videos/{self.key}"
        return {f"{prefix}/chunk_index": self.chunk, f"{prefix}/file_index": self.file,
                f"{prefix}/from_timestamp": float(start * tb), f"{prefix}/to_timestamp": float((start + duration) * tb)}

    def _close_file(self) -> None:
        self.out.close()
        self.out = self.stream = None
        self.offset = self.file_bytes = 0

    def abort(self) -> None:
        """Close the open file, whatever it holds (the caller removes the folder)."""
        if self.out is not None:
            out, self.out, self.stream = self.out, None, None
            with contextlib.suppress(Exception):  # a half-written file: the error that led here is the one to report
                out.close()

    def close(self) -> dict[str, Any] | None:
        """Finish the open file; returns the feature's `info` (None when no episode was written)."""
        if self.out is not None:
            self._close_file()
        return video_info(self.path(0, 0)) if self.episodes else None
