"""Browser-playable videos: H.264 mp4 files written through imageio-ffmpeg (it ships its own ffmpeg binary).

Frames stream to ffmpeg one at a time (an episode never sits in memory), into a temp file beside the
target that is renamed onto it when the video is complete: a reader never sees half a video.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

CODEC = "libx264"
"""ffmpeg's H.264 encoder: what browsers play in an mp4 (``yuv420p`` pixels, even frame sizes)."""


class VideoRecorder:
    """An H.264 mp4 at ``path``, ``fps`` frames per second; use as a context manager, :meth:`add` each frame.

    :param path: the ``.mp4`` to write (its folder is created); replaced only when the video is complete.
    :param fps: frames per second of playback.
    """

    def __init__(self, path: str | Path, fps: float) -> None:
        self.path, self.fps = Path(path), float(fps)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(f".{self.path.stem}.{secrets.token_hex(4)}.tmp{self.path.suffix or '.mp4'}")
        self.writer: Any = None
        self.size: tuple[int, int] | None = None
        self.frames = 0

    def add(self, frame: np.ndarray) -> None:
        """Append an (H, W, 3) RGB uint8 frame; every frame must have the first one's size."""
        frame = np.asarray(frame, dtype=np.uint8)
        height, width = frame.shape[:2]
        if self.writer is None:
            import imageio_ffmpeg

            self.size = (width, height)
            self.writer = imageio_ffmpeg.write_frames(
                str(self.tmp), self.size, fps=self.fps, codec=CODEC, pix_fmt_out="yuv420p", macro_block_size=2,
                ffmpeg_log_level="error", output_params=["-movflags", "+faststart"],
            )
            self.writer.send(None)  # start ffmpeg
        elif (width, height) != self.size:
            raise ValueError(f"video frame of {width}x{height}, but the video is {self.size[0]}x{self.size[1]}")
        self.writer.send(np.ascontiguousarray(frame[..., :3]))
        self.frames += 1

    def __enter__(self) -> VideoRecorder:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, tb: TracebackType | None) -> None:
        try:
            if self.writer is not None:
                self.writer.close()  # waits for ffmpeg to finish the file
        except BaseException:
            self.tmp.unlink(missing_ok=True)
            raise
        if kind is None and self.frames:
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)


def video_codec(path: str | Path) -> str:
    """The codec of a video file as ffmpeg names it (``"h264"``), read with imageio-ffmpeg's own ffmpeg."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    try:
        return str(next(reader)["codec"])
    finally:
        reader.close()


__all__ = ["CODEC", "VideoRecorder", "video_codec"]
