"""The mp4 side of the LeRobot v3.0 format (PyAV): one encoder per camera file, random access by timestamp.

A camera's episodes are concatenated in one mp4 (until it reaches the size limit); meta/episodes stores each
episode's from/to timestamp, and a frame is the one nearest (episode from_timestamp + frame timestamp), as LeRobot
finds it.

Axis legend: n frames, H, W image height and width.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from amc_jax.lerobot.format import DatasetFormatError

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise


def _av():
    """PyAV, imported on first use: a dataset with PNG or no cameras is read and written without it."""
    try:
        import av
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "PyAV (`pip install av`) is needed to read or write mp4 camera streams; "
            "datasets written with --image-mode png need no video library"
        ) from e
    return av


# encoder name -> codec name recorded in info.json
VIDEO_CODECS = {"libsvtav1": "av1", "av1": "av1", "libx264": "h264", "h264": "h264"}


class VideoEncoder:
    """One open mp4 of one camera; episodes are appended and addressed by timestamp."""

    def __init__(self, path: Path, fps: int, height: int, width: int, codec: str, crf: int, gop: int):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.container = _av().open(str(path), mode="w")
        self.stream = self.container.add_stream(codec, rate=fps)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        opts = {"g": str(gop), "crf": str(crf)}
        if codec in ("libsvtav1", "av1"):
            opts["preset"] = "12"
        self.stream.options = opts
        self.frames = 0
        self.fps = fps

    def add(self, images: np.ndarray) -> tuple[float, float]:
        start = self.frames
        for img in images:
            frame = _av().VideoFrame.from_ndarray(np.ascontiguousarray(img, dtype=np.uint8), format="rgb24")
            frame.pts = self.frames
            for packet in self.stream.encode(frame):
                self.container.mux(packet)
            self.frames += 1
        return start / self.fps, self.frames / self.fps

    def size_mb(self) -> float:
        return self.path.stat().st_size / 2**20 if self.path.exists() else 0.0

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


class VideoDecoder:
    """Random access into one mp4 by timestamp, as LeRobot's PyAV backend does: seek to the keyframe at or before
    the first query, decode forward, keep the frame nearest each query and check it lies within tolerance."""

    def __init__(self, path: Path, tolerance_s: float):
        self.path = path
        self.container = _av().open(str(path))
        self.stream = self.container.streams.video[0]
        self.stream.thread_type = "AUTO"
        self.tolerance_s = tolerance_s

    def frames_at(self, timestamps: np.ndarray) -> np.ndarray:
        ts = np.asarray(timestamps, dtype=np.float64)
        first, last = float(ts.min()), float(ts.max())
        tb = float(self.stream.time_base)
        self.container.seek(max(0, int(first / tb) - 1), stream=self.stream, backward=True, any_frame=False)
        got_t, got_img = [], []
        for frame in self.container.decode(self.stream):
            t = float(frame.pts * tb)
            if t < first - self.tolerance_s:
                continue
            got_t.append(t)
            got_img.append(frame.to_ndarray(format="rgb24"))
            if t >= last - 1e-9:
                break
        if not got_t:
            raise DatasetFormatError(f"{self.path}: no frame decoded near t = {first:.4f} s")
        got_t = np.asarray(got_t)
        nearest = np.abs(got_t[None, :] - ts[:, None]).argmin(axis=1)
        err = np.abs(got_t[nearest] - ts)
        if err.max() > self.tolerance_s:
            i = int(err.argmax())
            raise DatasetFormatError(
                f"{self.path}: query t = {ts[i]:.4f} s, nearest decoded frame at {got_t[nearest[i]]:.4f} s"
                f" (tolerance {self.tolerance_s:.4f} s): timestamps and video disagree"
            )
        return np.stack([got_img[j] for j in nearest])

    def close(self) -> None:
        self.container.close()
