"""Video decoding with OpenCV (its bundled FFmpeg reads mp4 H.264/HEVC/mp4v, avi, mov, mkv)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable

import cv2

from rdc.errors import UserError

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".mpg", ".mpeg", ".webm")


def frame_name(index: int) -> str:
    return f"{index:06d}"


def _open(path: Path) -> cv2.VideoCapture:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise UserError(f"{path}: cannot open the video (unknown codec or broken file); "
                        "re-encode it, e.g. ffmpeg -i in.ext -c:v libx264 out.mp4")
    return capture


def probe(path: Path) -> dict:
    """fps, width, height and the number of frames really decodable (counted, not the header's)."""
    capture = _open(path)
    fps = capture.get(cv2.CAP_PROP_FPS) or 0.0
    width, height = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
    count = 0
    while capture.grab():
        count += 1
    capture.release()
    if count == 0:
        raise UserError(f"{path}: no decodable frame; re-encode it, e.g. ffmpeg -i in.ext -c:v libx264 out.mp4")
    return {"fps": float(fps) if fps > 0 else 30.0, "width": width, "height": height, "frames": count}


def extract_frames(path: Path, out_dir: Path, indices: Iterable[int] | None = None, quality: int = 95,
                   on_frame: Callable[[int], None] | None = None) -> int:
    """Write frames (all, or those in `indices`) as <out_dir>/<frame_name>.jpg; returns how many."""
    wanted = None if indices is None else set(int(i) for i in indices)
    last = None if wanted is None else max(wanted, default=-1)
    out_dir.mkdir(parents=True, exist_ok=True)
    capture = _open(path)
    written, index = 0, 0
    while last is None or index <= last:
        if wanted is not None and index not in wanted:
            if not capture.grab():
                break
        else:
            ok, frame = capture.read()
            if not ok:
                break
            cv2.imwrite(str(out_dir / f"{frame_name(index)}.jpg"), frame, [cv2.IMWRITE_JPEG_QUALITY, quality])
            written += 1
            if on_frame is not None:
                on_frame(index)
        index += 1
    capture.release()
    return written


class VideoWriter:
    """H.264 mp4 through imageio-ffmpeg's bundled ffmpeg (OpenCV's own writer has no H.264)."""

    def __init__(self, path: Path, fps: float, width: int, height: int, crf: int = 16):
        import imageio_ffmpeg

        self._writer = imageio_ffmpeg.write_frames(
            str(path), (width, height), fps=fps, codec="libx264", quality=None, macro_block_size=1,
            output_params=["-crf", str(crf), "-preset", "medium"], pix_fmt_out="yuv420p",
            ffmpeg_log_level="error")
        self._writer.send(None)

    def write_rgb(self, image) -> None:
        import numpy as np

        self._writer.send(np.ascontiguousarray(image))

    def close(self) -> None:
        self._writer.close()


class SequentialFrameReader:
    """Frames of a video by index, for indices that never go backwards (one decode pass)."""

    def __init__(self, path: Path):
        self.path = path
        self._capture = _open(path)
        self._next = 0

    def read(self, index: int):
        if index < self._next:
            self._capture.release()
            self._capture, self._next = _open(self.path), 0
        while self._next < index:
            if not self._capture.grab():
                return None
            self._next += 1
        ok, frame = self._capture.read()
        self._next += 1
        return frame if ok else None

    def close(self) -> None:
        self._capture.release()
