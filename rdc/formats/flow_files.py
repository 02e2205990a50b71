"""Optical-flow files: KITTI's 16-bit PNG, a dense `.npy`, Middlebury's `.flo`, and the workspace's
sparse `.npz` (only the pixels with flow). Flow is (H, W, 2) float32 pixels (u right, v down), NaN
where unknown. Readers raise UserError naming the file."""

from __future__ import annotations

import errno
from pathlib import Path

import cv2
import numpy as np

from rdc.errors import UserError
from rdc.io.npy import read_npy

KITTI_SCALE = 64.0
KITTI_OFFSET = 2.0 ** 15
FLO_MAGIC = 202021.25
FLO_UNKNOWN = 1e9  # Middlebury: a component above this is unknown


def kitti_flow_png(flow_px: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint16 in cv2's BGR order: B = valid, G = v * 64 + 2^15, R = u * 64 + 2^15."""
    valid = np.isfinite(flow_px).all(axis=2)
    flow64 = np.nan_to_num(flow_px.astype(np.float64))  # float32 has 1/256 px steps at 2^15: rounding would slip
    encoded = np.where(valid[..., None], np.round(flow64 * KITTI_SCALE + KITTI_OFFSET), 0)
    encoded = np.clip(encoded, 0, 65535).astype(np.uint16)
    return np.stack([valid.astype(np.uint16), encoded[..., 1], encoded[..., 0]], axis=2)


def write_kitti_flow(path: Path, flow_px: np.ndarray) -> None:
    if not cv2.imwrite(str(path), kitti_flow_png(flow_px)):
        raise OSError(errno.EIO, "the image could not be written (disk full?)", str(path))


def read_kitti_flow(path: Path) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 3 or raw.shape[2] != 3 or raw.dtype != np.uint16:
        detail = "unreadable" if raw is None else f"{raw.dtype}, shape {raw.shape}"
        raise UserError(f"{path}: not a KITTI flow PNG (16-bit, 3 channels; got {detail})")
    flow_px = (raw[..., [2, 1]].astype(np.float32) - KITTI_OFFSET) / KITTI_SCALE
    flow_px[raw[..., 0] == 0] = np.nan
    return flow_px


def write_flo(path: Path, flow_px: np.ndarray) -> None:
    height, width = flow_px.shape[:2]
    data = np.where(np.isfinite(flow_px), flow_px, np.float32(FLO_UNKNOWN * 10)).astype("<f4")
    with open(path, "wb") as f:
        f.write(np.array([FLO_MAGIC], "<f4").tobytes() + np.array([width, height], "<i4").tobytes())
        f.write(data.tobytes())


def read_flo(path: Path) -> np.ndarray:
    raw = Path(path).read_bytes()
    if len(raw) < 12 or np.frombuffer(raw[:4], "<f4")[0] != np.float32(FLO_MAGIC):
        raise UserError(f"{path}: not a Middlebury .flo file (no PIEH header)")
    width, height = (int(v) for v in np.frombuffer(raw[4:12], "<i4"))
    if width <= 0 or height <= 0 or len(raw) != 12 + width * height * 8:
        raise UserError(f"{path}: a .flo of {width}x{height} should hold {12 + max(width * height, 0) * 8} bytes, "
                        f"it has {len(raw)}")
    flow_px = np.frombuffer(raw[12:], "<f4").reshape(height, width, 2).astype(np.float32)
    flow_px[~(np.abs(flow_px) < FLO_UNKNOWN).all(axis=2)] = np.nan
    return flow_px


def read_flow_npy(path: Path) -> np.ndarray:
    flow_px = read_npy(path)
    if flow_px.dtype.kind != "f" or flow_px.ndim != 3 or flow_px.shape[2] != 2:
        raise UserError(f"{path}: flow of shape {flow_px.shape} ({flow_px.dtype}), expected H x W x 2 floats")
    return flow_px.astype(np.float32)


READERS = {".png": read_kitti_flow, ".npy": read_flow_npy, ".flo": read_flo}


def read_flow(path: Path) -> np.ndarray:
    """Any of the readable layouts, by suffix."""
    reader = READERS.get(Path(path).suffix.lower())
    if reader is None:
        raise UserError(f"{path}: unknown flow format (expected .png, .npy or .flo)")
    return reader(Path(path))


def write_sparse(path: Path, flow_px: np.ndarray) -> None:
    """The workspace's layout: `mask` (the pixels with flow, np.packbits of the H x W booleans),
    `flow_px` (N x 2 float32, those pixels' flow in row order) and the image's `shape`, not
    compressed: deflate took half of render_flow's time for 17 % less (the flow's float32 bits
    hardly compress; the large preset's grid flight: 1.44 -> 1.70 MB a pair, 91 -> 16 ms to write)."""
    seen = np.isfinite(flow_px).all(axis=2)
    partial = path.with_name(f".{path.stem}.partial.npz")
    np.savez(partial, mask=np.packbits(seen), flow_px=flow_px[seen].astype(np.float32),
             shape=np.array(flow_px.shape[:2]))
    partial.replace(path)


def read_sparse(path: Path) -> np.ndarray:
    """write_sparse's layout, or the earlier one (`rows`, `cols` uint16 of the pixels with flow)."""
    with np.load(path) as data:
        height, width = (int(n) for n in data["shape"])
        flow_px = np.full((height, width, 2), np.nan, np.float32)
        if "mask" in data:
            seen = np.unpackbits(data["mask"], count=height * width).reshape(height, width).astype(bool)
            flow_px[seen] = data["flow_px"]
        else:
            flow_px[data["rows"].astype(int), data["cols"].astype(int)] = data["flow_px"]
    return flow_px


def flow_folder(stride: int) -> str:
    """The dataset's folder of a stride's flow: flow/ for consecutive frames, flow_<k>/ else."""
    return "flow" if stride == 1 else f"flow_{stride}"


def export_flow(target: Path, flow_dir: Path, depth_dir: Path, width: int, height: int,
                files: tuple = ("png", "npy")) -> int:
    """render_flow's sparse maps of one sequence (`flow_dir`: flow/<sequence>/) as `<frame>.png`
    (KITTI) and/or `<frame>.npy` (`files`) in `target`/flow[_<k>]/, resized to width x height as
    export pools the depth (rdc.geometry.flow.resize_flow); the pairs written."""
    from rdc.geometry.flow import resize_flow

    if not files:
        return 0
    written = 0
    for stride_dir in sorted(flow_dir.glob("stride_*")):
        folder = target / flow_folder(int(stride_dir.name.removeprefix("stride_")))
        folder.mkdir(parents=True, exist_ok=True)
        for path in sorted(stride_dir.glob("*.npz")):
            flow_px = read_sparse(path)
            if flow_px.shape[:2] != (height, width):
                flow_px = resize_flow(flow_px, np.load(depth_dir / f"{path.stem}.npy"), width, height)
            if "png" in files:
                write_kitti_flow(folder / f"{path.stem}.png", flow_px)
            if "npy" in files:
                np.save(folder / f"{path.stem}.npy", flow_px)
            written += 1
    return written


# bytes a pixel of a pair's files, at most: float32 u, v; a 3-channel uint16 PNG, mostly empty (0.4 measured)
FLOW_FILE_BYTES_PER_PX = {"npy": 8.0, "png": 2.0}


def flow_bytes(flow_dir: Path, pixels: int, files: tuple = ("png", "npy")) -> int:
    """About what export_flow writes for a sequence, at most."""
    pairs = sum(1 for _ in flow_dir.glob("stride_*/*.npz")) if flow_dir.is_dir() else 0
    return int(pairs * pixels * sum(FLOW_FILE_BYTES_PER_PX[f] for f in set(files)))
