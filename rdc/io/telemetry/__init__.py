"""Telemetry importers: a drone's or phone's position log -> `<stem>_metadata.csv` (one row per frame).

One module per source format, each with `read(path, **options) -> Track` (times in seconds):
`dji_srt` (DJI's per-frame .SRT subtitles, times relative to the video's start), `gpx` (a GPS
track, absolute UTC times), `csv_map` (any CSV, with a map from our column names to its own).
`frames_table` resamples a track at the frames' times (linear interpolation; frames outside the
track get no position) into the table `rdc.io.metadata.read_user_metadata` reads.

Altitudes are written as the source gives them, plus `altitude_offset_m`: they must be in the
scan's vertical datum (docs/guide.md, "Vertical datum"). A track that carries the camera's attitude
(a flight log's gimbal columns, an enterprise drone's SRT `gb_yaw`) adds `yaw_deg`, `pitch_deg`,
`roll_deg` (rdc.geometry.attitude's convention), which prepare_videos turns into `qw qx qy qz`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from rdc.errors import UserError

FORMATS = ("dji-srt", "gpx", "csv")
ATTITUDE_FIELDS = ("yaw_deg", "pitch_deg", "roll_deg")


@dataclass
class Track:
    """Positions over time: `time_s` relative to the video's start when `absolute` is False, else
    seconds since the Unix epoch (UTC)."""

    time_s: np.ndarray
    latitude: np.ndarray
    longitude: np.ndarray
    altitude: np.ndarray
    absolute: bool
    source: str
    # The camera's attitude in degrees (rdc.geometry.attitude: heading from true north, pitch from
    # the horizontal, roll), None when the source carries none.
    yaw_deg: np.ndarray | None = None
    pitch_deg: np.ndarray | None = None
    roll_deg: np.ndarray | None = None

    def __post_init__(self):
        order = np.argsort(self.time_s, kind="stable")
        for name in ("time_s", "latitude", "longitude", "altitude") + ATTITUDE_FIELDS:
            if getattr(self, name) is not None:
                setattr(self, name, np.asarray(getattr(self, name), float)[order])
        if len(self.time_s) == 0:
            raise UserError(f"{self.source}: no position found")


def reader(kind: str):
    """The `read` function of a format name (`rdc metadata --from`)."""
    from rdc.io.telemetry import csv_map, dji_srt, gpx

    readers = {"dji-srt": dji_srt.read, "gpx": gpx.read, "csv": csv_map.read}
    if kind not in readers:
        raise UserError(f"--from {kind!r}: expected one of {', '.join(FORMATS)}")
    return readers[kind]


def frame_times_s(n_frames: int, fps: float) -> np.ndarray:
    return np.arange(n_frames) / float(fps)


def frames_table(track: Track, n_frames: int, fps: float, video_start_s: float | None = None,
                 offset_s: float = 0.0, altitude_offset_m: float = 0.0, max_gap_s: float = 2.0) -> pd.DataFrame:
    """One row per frame: frame, time_us, latitude, longitude, altitude, location_valid. A frame's
    telemetry time is its video time + `offset_s` (+ `video_start_s` for an absolute track); frames
    farther than `max_gap_s` from any track sample get no position."""
    if track.absolute and video_start_s is None:
        raise UserError(f"{track.source}: the track has absolute times: give the video's start time "
                        "(--start, or a video whose file records its creation time)")
    video_s = frame_times_s(n_frames, fps)
    wanted = video_s + offset_s + (video_start_s if track.absolute else 0.0)
    nearest_gap = _gap_to_samples(track.time_s, wanted)
    valid = (wanted >= track.time_s[0] - 0.5 / fps) & (wanted <= track.time_s[-1] + 0.5 / fps) & (nearest_gap <= max_gap_s)
    table = pd.DataFrame({"frame": np.arange(n_frames), "time_us": np.round(video_s * 1e6).astype(np.int64)})
    for name in ("latitude", "longitude", "altitude"):
        values = np.interp(wanted, track.time_s, getattr(track, name))
        table[name] = np.where(valid, values, np.nan)
    table["altitude"] += altitude_offset_m
    table["location_valid"] = valid.astype(int)
    if track.yaw_deg is not None:
        known = np.isfinite(track.yaw_deg) & np.isfinite(track.pitch_deg) & np.isfinite(track.roll_deg)
        times = track.time_s[known]
        oriented = valid & _within(times, wanted, 0.5 / fps, max_gap_s)
        for name in ATTITUDE_FIELDS:
            angles = interpolate_degrees(wanted, times, getattr(track, name)[known])
            table[name] = np.where(oriented, angles, np.nan)
    return table


def _within(samples: np.ndarray, wanted: np.ndarray, margin_s: float, max_gap_s: float) -> np.ndarray:
    """Times inside the samples' span (give or take `margin_s`) and within `max_gap_s` of one."""
    if len(samples) == 0:
        return np.zeros(len(wanted), bool)
    return ((wanted >= samples[0] - margin_s) & (wanted <= samples[-1] + margin_s)
            & (_gap_to_samples(samples, wanted) <= max_gap_s))


def interpolate_degrees(wanted: np.ndarray, times: np.ndarray, degrees: np.ndarray) -> np.ndarray:
    """Angles at `wanted` times, linearly between samples along the shorter way round (179 then -179
    passes through 180, not 0), in (-180, 180]."""
    if len(times) == 0:
        return np.full(len(wanted), np.nan)
    unwrapped = np.degrees(np.unwrap(np.radians(degrees)))
    values = np.interp(wanted, times, unwrapped)
    return 180.0 - np.mod(180.0 - values, 360.0)


def _gap_to_samples(samples: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    index = np.clip(np.searchsorted(samples, wanted), 1, max(len(samples) - 1, 1))
    before = samples[np.maximum(index - 1, 0)]
    after = samples[np.minimum(index, len(samples) - 1)]
    return np.minimum(np.abs(wanted - before), np.abs(after - wanted))


def default_output(video: Path) -> Path:
    return Path(video).with_name(f"{Path(video).stem}_metadata.csv")


def write_table(path: Path, table: pd.DataFrame) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(path, index=False, float_format="%.12g")


def video_start_time_s(video: Path) -> float | None:
    """The creation time a video file records (mp4 `creation_time`, UTC), as epoch seconds; None
    when it has none. Read with the ffmpeg that imageio-ffmpeg ships."""
    import re
    import subprocess

    import imageio_ffmpeg

    result = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(video)],
                            capture_output=True, text=True)
    found = re.search(r"creation_time\s*:\s*(\S+)", result.stderr)
    return parse_time_s(found.group(1)) if found else None


def parse_time_s(text: str) -> float:
    """ISO 8601 (`2023-05-12T14:23:05.5Z`, `2023-05-12 14:23:05`; no zone: UTC) -> epoch seconds."""
    stamp = pd.Timestamp(str(text).strip())
    stamp = stamp.tz_localize("UTC") if stamp.tzinfo is None else stamp.tz_convert("UTC")
    return stamp.value / 1e9


def convert(kind: str, telemetry: Path, video: Path | None = None, out: Path | None = None,
            frames: int | None = None, fps: float | None = None, start: str | None = None,
            offset_s: float = 0.0, altitude_offset_m: float = 0.0, **options) -> tuple[Path, pd.DataFrame]:
    """`rdc metadata`: read `telemetry` (format `kind`), resample it at the video's frames (counted
    in `video`, or `frames` at `fps`) and write `<stem>_metadata.csv` (or `out`)."""
    from rdc.io.video import probe

    if video is None and (frames is None or fps is None):
        raise UserError("rdc metadata: give --video, or --frames and --fps")
    for given, what in ((telemetry, "telemetry"), (video, "video")):
        if given is not None and not Path(given).is_file():
            raise UserError(f"{given}: no such {what} file")
    info = probe(Path(video)) if video is not None else {"frames": frames, "fps": fps}
    track = reader(kind)(Path(telemetry), **options)
    start_s = parse_time_s(start) if start else (video_start_time_s(Path(video)) if video and track.absolute else None)
    table = frames_table(track, int(frames or info["frames"]), float(fps or info["fps"]), start_s, offset_s,
                         altitude_offset_m)
    if not table.location_valid.any():
        raise UserError(f"{telemetry}: no frame falls inside the track's time span "
                        f"({track.time_s[0]:.1f}-{track.time_s[-1]:.1f} s): check --start / --offset")
    target = Path(out) if out else default_output(Path(video) if video else Path(telemetry))
    write_table(target, table)
    return target, table
