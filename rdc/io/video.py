"""Video decoding with OpenCV (its bundled FFmpeg reads mp4 H.264/HEVC/mp4v, avi, mov, mkv)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np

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
    """fps, width, height, the number of frames really decodable (counted, not the header's), and
    `constant_rate`: whether every frame's timestamp is its index / fps (to half a frame), the condition
    for a seek by frame index to land on the frame a decoding from the start would give."""
    capture = _open(path)
    fps = capture.get(cv2.CAP_PROP_FPS) or 0.0
    width, height = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
    times_ms = []
    while capture.grab():
        times_ms.append(capture.get(cv2.CAP_PROP_POS_MSEC))
    capture.release()
    if not times_ms:
        raise UserError(f"{path}: no decodable frame; re-encode it, e.g. ffmpeg -i in.ext -c:v libx264 out.mp4")
    fps = float(fps) if fps > 0 else 30.0
    return {"fps": fps, "width": width, "height": height, "frames": len(times_ms),
            "constant_rate": constant_rate(np.asarray(times_ms), fps)}


def constant_rate(times_ms: np.ndarray, fps: float) -> bool:
    """Whether frame i's timestamp is times_ms[0] + i * 1000 / fps within half a frame, every frame."""
    expected = times_ms[0] + np.arange(len(times_ms)) * 1000.0 / fps
    return bool(np.all(np.abs(times_ms - expected) < 500.0 / fps))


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
    """Frames of a video by index, for indices that never go backwards (one decode pass). With `seek`
    (a constant-rate video: probe's `constant_rate`), the first read and any jump of more than
    SEEK_MIN_FRAMES seek to the frame (OpenCV decodes from the keyframe before it) instead of decoding
    every frame from the start: a chunk of a long video costs its own frames, not all before it."""

    SEEK_MIN_FRAMES = 48  # below this a jump is decoded through: a seek decodes from a keyframe anyway

    def __init__(self, path: Path, seek: bool = False):
        self.path, self.seek = path, seek
        self._capture = _open(path)
        self._next = 0

    def read(self, index: int):
        if index < self._next:
            self._capture.release()
            self._capture, self._next = _open(self.path), 0
        if self.seek and index - self._next > self.SEEK_MIN_FRAMES:
            self._seek(index)
        while self._next < index:
            if not self._capture.grab():
                return None
            self._next += 1
        ok, frame = self._capture.read()
        self._next += 1
        return frame if ok else None

    def _seek(self, index: int) -> None:
        """Position at `index`; where OpenCV lands elsewhere, back to the start (decoded through)."""
        if self._capture.set(cv2.CAP_PROP_POS_FRAMES, index) and \
                int(round(self._capture.get(cv2.CAP_PROP_POS_FRAMES))) == index:
            self._next = index
            return
        self._capture.release()
        self._capture, self._next = _open(self.path), 0

    def close(self) -> None:
        self._capture.release()


DECODING_FILE = "decoding.json"  # beside a video's frames: {"constant_rate": bool} from probe


def write_decoding(video_dir: Path, info: dict) -> None:
    """Record how the video's frames may be decoded later (save_space): what open_frames reads."""
    (video_dir / DECODING_FILE).write_text(json.dumps({"constant_rate": bool(info["constant_rate"])}) + "\n")


def open_frames(video_dir: Path) -> SequentialFrameReader:
    """The reader of a prepared video (videos/<stem>/: source.txt, decoding.json): seeking when the video
    is constant-rate, decoding from the start otherwise (a folder prepared before decoding.json too)."""
    info = video_dir / DECODING_FILE
    seek = info.is_file() and bool(json.loads(info.read_text()).get("constant_rate"))
    return SequentialFrameReader(Path((video_dir / "source.txt").read_text().strip()), seek=seek)
