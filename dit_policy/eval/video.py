"""Episode videos of an evaluation: H.264 mp4 files written with PyAV (`av`)."""

from __future__ import annotations

import os
import re
from fractions import Fraction
from pathlib import Path

import numpy as np


def slug(text: str, max_len: int = 60) -> str:
    """`text` as a file-name part: lower case, runs of other characters -> '-', at most `max_len` chars."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")[:max_len].rstrip("-") or "x"


def video_name(task: str, episode: int, instruction: str, success: bool) -> str:
    """File name of one episode's video, e.g. 'reach-v3__ep0__reach-the-red-goal__success.mp4'."""
    return f"{task}__ep{episode}__{slug(instruction)}__{'success' if success else 'failure'}.mp4"


def write_video(path: str | os.PathLike[str], frames: np.ndarray, fps: int = 30) -> Path:
    """Write uint8 frames [T, h, w, 3] (h, w even) as an H.264 (yuv420p) mp4; atomically (temp + rename)."""
    import av

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"frames must be uint8 [T>0, h, w, 3], got {frames.dtype} {frames.shape}")
    h, w = frames.shape[1:3]
    if h % 2 or w % 2:
        raise ValueError(f"H.264 needs even frame sizes, got {h}x{w}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        with av.open(str(tmp), mode="w") as container:
            stream = container.add_stream("libx264", rate=Fraction(int(fps)))
            stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
            stream.options = {"crf": "23", "preset": "veryfast"}
            for img in frames:
                container.mux(
                    stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24"))
                )
            container.mux(stream.encode())  # flush
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
