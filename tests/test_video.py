"""Frames decoded later (save_space): a chunk starting at frame k reads, from a seek, the frames a
decoding from the start gives; a variable-rate video, where a seek by index lands elsewhere, is
decoded from the start."""

import json

import cv2
import imageio_ffmpeg
import numpy as np
import pytest

import rdc.io.video as video
from rdc.io.video import SequentialFrameReader, open_frames, probe, write_decoding

FRAMES = 150


def _write(path, extra=()):
    """A 10 fps H.264 video of a texture sliding by a pixel a frame: keyframe every 12, B-frames."""
    writer = imageio_ffmpeg.write_frames(str(path), (96, 64), fps=10, codec="libx264", quality=None,
                                         macro_block_size=1, pix_fmt_out="yuv420p", ffmpeg_log_level="error",
                                         output_params=["-crf", "20", "-g", "12", "-bf", "3", *extra])
    writer.send(None)
    texture = np.random.default_rng(0).integers(0, 255, (64, 96 + FRAMES, 3), dtype=np.uint8)
    for i in range(FRAMES):
        writer.send(np.ascontiguousarray(texture[:, i:i + 96]))
    writer.close()
    return path


def _all_frames(path):
    capture, frames = cv2.VideoCapture(str(path)), []
    while True:
        ok, frame = capture.read()
        if not ok:
            return frames
        frames.append(frame)


@pytest.fixture
def grabs(monkeypatch):
    """How many frames the readers decoded without returning them (grab calls)."""
    count = {"n": 0}
    opened = video._open

    class Counting:
        def __init__(self, capture):
            self._capture = capture

        def grab(self):
            count["n"] += 1
            return self._capture.grab()

        def __getattr__(self, name):
            return getattr(self._capture, name)

    monkeypatch.setattr(video, "_open", lambda path: Counting(opened(path)))
    return count


def _chunk(path, start, length, seek):
    reader = SequentialFrameReader(path, seek=seek)
    frames = [reader.read(i) for i in range(start, min(start + length, FRAMES))]
    reader.close()
    return frames


def test_a_chunk_from_a_seek_gives_the_frames_of_a_decoding_from_the_start(tmp_path, grabs):
    path = _write(tmp_path / "cfr.mp4")
    info = probe(path)
    assert info["frames"] == FRAMES and info["constant_rate"]
    truth = _all_frames(path)
    assert len(truth) == FRAMES and not np.array_equal(truth[0], truth[1])
    for start in (0, 30, 49, 60, 77, 100, 143):  # keyframes at multiples of 12: on one, between, near the end
        grabs["n"] = 0
        frames = _chunk(path, start, 10, seek=True)
        assert len(frames) == len(truth[start:start + 10])
        assert all(np.array_equal(a, b) for a, b in zip(frames, truth[start:start + 10])), start
        # no decoding through the frames before the chunk once past SEEK_MIN_FRAMES
        assert grabs["n"] == (start if start <= SequentialFrameReader.SEEK_MIN_FRAMES else 0)
    reader = SequentialFrameReader(path, seek=True)  # jumps forward and back inside one reader
    for index in (5, 90, 91, 140, 20, 120):
        assert np.array_equal(reader.read(index), truth[index]), index
    assert reader.read(FRAMES) is None


def test_a_variable_rate_video_is_decoded_from_the_start(tmp_path):
    path = _write(tmp_path / "vfr.mp4", ["-vf", "setpts='if(lt(N,40),N,N+20)/(10*TB)'", "-fps_mode", "vfr"])
    info = probe(path)
    assert info["frames"] == FRAMES and not info["constant_rate"]
    truth = _all_frames(path)
    # what the check guards against: a seek by index lands on another frame in such a video
    assert not np.array_equal(_chunk(path, 100, 1, seek=True)[0], truth[100])
    folder = tmp_path / "videos" / "vfr"
    folder.mkdir(parents=True)
    (folder / "source.txt").write_text(f"{path}\n")
    write_decoding(folder, info)
    assert json.loads((folder / "decoding.json").read_text()) == {"constant_rate": False}
    reader = open_frames(folder)
    assert not reader.seek
    assert all(np.array_equal(reader.read(i), truth[i]) for i in range(100, 110))
    write_decoding(folder, dict(info, constant_rate=True))
    assert open_frames(folder).seek
    (folder / "decoding.json").unlink()  # prepared before decoding.json existed: from the start
    assert not open_frames(folder).seek
